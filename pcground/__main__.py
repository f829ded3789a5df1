"""``python -m pcground``: the ``pcground`` command line."""

from .cli import console_main

if __name__ == "__main__":
    console_main()
