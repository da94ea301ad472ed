"""``python -m app [FILE.mkv]``: open the PINA Studio window (same as ``pina-studio gui``)."""

import sys

from app.cli import main

if __name__ == "__main__":
    sys.exit(main(["gui", *sys.argv[1:]]))
