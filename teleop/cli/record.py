"""``palpate record`` and ``palpate replay``."""

from teleop.record import add_record_arguments, add_replay_arguments, run_record, run_replay  # noqa: F401
