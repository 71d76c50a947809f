"""Pure math of eyesync: kinematics, camera model, factors and initialisation.

No I/O, no Zenoh, no files: everything here is a function of arrays.
"""
