"""Human tracking: the source contract, the UDP feed (JSON, validated) and its relay into the loop.

See ``docs/tracking.md`` for the feed's format and clock conventions.
"""

from cellctl.tracking.schema import FeedError, FeedLimits, FeedSample, encode_sample, parse_datagram
from cellctl.tracking.source import SOURCES, HumanSource, create_source

__all__ = [
    "SOURCES",
    "FeedError",
    "FeedLimits",
    "FeedSample",
    "HumanSource",
    "create_source",
    "encode_sample",
    "parse_datagram",
]
