"""Errors that name the bad input (mirrors nlsoft_min/errors.py)."""


class InputError(ValueError):
    """A bad file or value; the message names it and says what is wrong."""
