"""Training drivers of jaxtrack (``jaxtrack train-tvnn``; gradient tuning later): short drivers over pure steps."""
