"""``palpate plot``."""

from teleop.record.plots import add_plot_arguments, run_plot  # noqa: F401
