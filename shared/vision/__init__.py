"""Robot vision maths (seed section 3).

So far: tolerance intervals (``tolerance``); calibration, distance resolution and
de-interlacing follow.
"""
