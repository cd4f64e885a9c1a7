"""Sessions: recording, the session file, its library, replay and export."""

from pathlib import Path

DEFAULT_DIR = Path("recordings")  # where sessions are kept, relative to where the console started
