"""Errors the command line reports to the user without a traceback.

``InputError`` is raised for bad user input: a file that is missing, malformed or holds
the wrong shapes, or a value outside its allowed range. Its message is one line that
names the file or value and what is wrong, e.g. ``data.csv: column 'l3' is missing``;
the CLI prints it as one stderr line and exits with status 2.
"""


class InputError(ValueError):
    """Bad user input (file or value); the message is one line naming it and the problem."""
