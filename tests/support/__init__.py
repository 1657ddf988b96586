"""Helpers and fixtures the tests share (a test module imports these, never another
test module)."""
