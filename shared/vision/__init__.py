"""Robot vision maths (seed section 3).

- ``deinterlace``: field split/weave, bob with the seed's 8-tap kernels (eqs. 6-7).
- ``calibration``: pinhole + distortion calibration (mono, stereo) through OpenCV, pixel rays.
- ``laser``: sub-pixel laser spot detection with clear refusals.
- ``distance``: distance from the cameras' rays (eqs. 8-17, law of sines, least squares).
- ``tolerance``: tolerance intervals (eqs. 20-31 corrected, Student-t, calibrated).
- ``target``: printable calibration targets.
"""
