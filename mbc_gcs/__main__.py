"""``python -m mbc_gcs``: the command line."""

from .cli import run

if __name__ == "__main__":  # not when a spawned worker process imports this module (J_opt beside a flight)
    run()
