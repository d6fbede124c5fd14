"""``palpate view``."""

from teleop.viewer import add_view_arguments, run_view  # noqa: F401
