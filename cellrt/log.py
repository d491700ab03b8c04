"""Process logging: terse lines on stderr, debug detail with --debug."""

from __future__ import annotations

import logging
import os


def setup_logging(debug: bool = False) -> None:
    level = logging.DEBUG if debug or os.environ.get("CELLRT_DEBUG") else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s", datefmt="%H:%M:%S")
