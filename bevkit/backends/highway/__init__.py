"""highway-env backend: highway, merge, roundabout and intersection scenarios."""
