"""Vehicle plants: one vehicle per function, continuous dynamics plus a fixed-step discrete stepper."""
