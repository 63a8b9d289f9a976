"""The simulated robot rig: the stand-in for hardware we do not have (tests, benchmarks, demo).

``cross``: the seed's four-camera cross and its spot observations; ``render``: ray-cast
cameras with distortion over planes and cylinders; ``scene``: the patient (skin, wound
tissues, laser spot, exposure, interlaced capture with breathing) with ground truth;
``boards``: rendered calibration targets and the rig's calibration procedure;
``cli``: ``telemed sim`` to write such captures to disk.
"""
