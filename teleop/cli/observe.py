"""``palpate observe``."""

from estimation.offline import add_observe_arguments, run_observe  # noqa: F401
