"""MuJoCo digital twin of the DRMA robot."""
