"""The public surface of ``jaxtrack`` is explicit and importable (later work builds on these names)."""

import jaxtrack

EXPECTED = {
    "ClosedLoop", "ConfigError", "JaxtrackError", "LoopParams", "LoopState", "ParameterError", "Record", "SURFACES",
    "TrackedParams", "TrackedState", "TrackedVehicle", "__version__", "batch_rollout", "crawler_velocity",
    "distribution", "engine", "first_order", "heading", "position", "rollout", "sensors", "shard_batch", "sharded_batch_rollout",
    "state_derivative", "terrain", "track_traction", "tracked", "trajectories", "tvnn", "adrc", "terramechanics", "rover", "pdw",
    "surrogates",
}


def test_public_names_are_pinned_and_importable():
    assert set(jaxtrack.__all__) == EXPECTED
    for name in jaxtrack.__all__:
        assert getattr(jaxtrack, name) is not None


def test_core_signatures():
    import inspect

    assert list(inspect.signature(jaxtrack.track_traction).parameters) == [
        "slip", "normal_force", "mu", "shear_modulus", "contact_length"
    ]
    signature = inspect.signature(jaxtrack.state_derivative)
    assert list(signature.parameters) == ["params", "state", "torque", "nodes"]
    assert signature.parameters["nodes"].default == 8  # optional: the skid-resistance quadrature's node count
    assert "num_steps" in inspect.signature(jaxtrack.rollout).parameters
