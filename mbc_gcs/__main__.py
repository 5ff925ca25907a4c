"""``python -m mbc_gcs``: the command line."""

from .cli import run

run()
