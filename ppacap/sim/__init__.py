"""The built-in simulator: a walking anny actor, a kinematic drone and a ray-cast RGB-D camera (docs/simulator.md)."""
