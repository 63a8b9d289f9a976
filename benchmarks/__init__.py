"""Benchmarks run by ``telemed bench NAME``; each measures our code beside an anchor."""
