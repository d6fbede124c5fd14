"""``palpate slave``."""

from teleop.nodes.slave import add_slave_arguments, run_slave  # noqa: F401
