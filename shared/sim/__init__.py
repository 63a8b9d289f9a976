"""The simulated robot rig: the stand-in for hardware we do not have (tests, benchmarks, demo).

So far: the four-camera cross geometry and spot observations (``cross``); rendered skin,
wounds and interlaced capture follow with the vision issue.
"""
