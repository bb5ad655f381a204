"""The closed-loop agent: live rasterisation, model inputs, policies and the control loop."""
