"""The robot daemon: captures, measures, codes and streams a visit (seed sections 3-4)."""
