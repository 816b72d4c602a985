"""The errors the tool reports to its user: one line each, never a traceback."""


class HrftcError(Exception):
    """Base of every error the CLI turns into a one-line message and a non-zero exit."""

    exit_code = 1


class InputError(HrftcError):
    """A file or option the user gave is wrong: names what was wrong and what was expected."""

    exit_code = 2


class BuildError(HrftcError):
    """The C compiler is missing or rejected the generated sources."""

    exit_code = 3
