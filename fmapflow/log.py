"""Logging set-up: the library logs under the ``fmapflow`` logger; the CLI configures it."""

from __future__ import annotations

import logging

__all__ = ["get_logger", "configure", "quiet_dask"]

_DASK_LEVEL = [logging.WARNING]


def get_logger(name: str) -> logging.Logger:
    """Logger for a module (``fmapflow.<module>``)."""
    return logging.getLogger(name if name.startswith("fmapflow") else f"fmapflow.{name}")


def configure(verbosity: int = 0) -> None:
    """Configure root logging for command-line use: 0 = INFO, >=1 = DEBUG, <0 = WARNING."""
    if verbosity == 0:
        level = logging.INFO
    else:
        level = logging.DEBUG if verbosity > 0 else logging.WARNING
    logging.basicConfig(
        level=level,
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    logging.getLogger("fmapflow").setLevel(level)
    # Dask's own INFO chatter (workers joining, comms closing) buries progress lines;
    # -vv shows it.
    _DASK_LEVEL[0] = logging.DEBUG if verbosity > 1 else logging.WARNING
    quiet_dask()


def quiet_dask() -> None:
    """Re-apply the Dask log level (importing distributed resets its loggers)."""
    for name in ("distributed", "bokeh", "tornado"):
        logging.getLogger(name).setLevel(_DASK_LEVEL[0])
    if _DASK_LEVEL[0] > logging.DEBUG:
        # distributed's own default: the dashboard's bokeh server warns at every start that
        # its websocket origin is "*" (the server itself listens on 127.0.0.1 only)
        logging.getLogger("bokeh").setLevel(logging.ERROR)
