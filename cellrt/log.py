"""Process logging: terse lines on stderr, debug detail with --debug."""

from __future__ import annotations

import logging
import os


def setup_logging(debug: bool = False) -> None:
    level = logging.DEBUG if debug or os.environ.get("CELLRT_DEBUG") else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s", datefmt="%H:%M:%S")
    # transitions logs every callback at INFO: that is debugging detail, not an operator's news.
    logging.getLogger("transitions").setLevel(logging.DEBUG if os.environ.get("CELLRT_DEBUG_MACHINE") else logging.WARNING)
