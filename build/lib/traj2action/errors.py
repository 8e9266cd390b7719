"""Errors a user can act on: the message says what went wrong and what to do, so the CLI prints it
without a traceback (``TRAJ2ACTION_DEBUG=1`` shows one)."""


class RunError(RuntimeError):
    """A job that cannot go on as asked (too few successful demos, a run folder made by another command)."""
