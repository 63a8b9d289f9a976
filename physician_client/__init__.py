"""The physician client: live view, previous-visit comparison, measurements."""
