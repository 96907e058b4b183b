"""Defaults the command line's parser needs at start-up (no numpy, no scipy: ``--help`` stays fast)."""

#: Runs of more macro steps are refused before anything runs (``--max-steps``).
DEFAULT_MAX_STEPS = 10 ** 8
