"""Emulated CAN arms: CiA 402 drives and the AgileX PiPER, on a python-can bus, with a
pluggable joint model (the MuJoCo arm for real physics)."""
