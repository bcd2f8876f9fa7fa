"""Spoken or slot durations ("30 seconds", "a minute and a half", "PT1M30S") in seconds.

The WAIT_TIME voice command carries its duration as text in ``VoiceInput.area`` (Alexa's
AMAZON.DURATION slot gives ISO 8601, a REST client may send words or digits). A bare number is
seconds. Anything that is not clearly a positive, finite duration gives ``None``.
"""

from __future__ import annotations

import math
import re

_UNITS_S = {
    "ms": 0.001, "millisecond": 0.001, "milliseconds": 0.001,
    "s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "seconds": 1.0,
    "m": 60.0, "min": 60.0, "mins": 60.0, "minute": 60.0, "minutes": 60.0,
    "h": 3600.0, "hr": 3600.0, "hrs": 3600.0, "hour": 3600.0, "hours": 3600.0,
}  # fmt: skip
_SMALL = {
    "zero": 0, "one": 1, "two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7,
    "eight": 8, "nine": 9, "ten": 10, "eleven": 11, "twelve": 12, "thirteen": 13, "fourteen": 14,
    "fifteen": 15, "sixteen": 16, "seventeen": 17, "eighteen": 18, "nineteen": 19, "couple": 2,
    "hundred": 100,
}  # fmt: skip
_TENS = {"twenty": 20, "thirty": 30, "forty": 40, "fifty": 50, "sixty": 60, "seventy": 70, "eighty": 80, "ninety": 90}
_ISO = re.compile(r"^P(?:(?P<d>\d+(?:\.\d+)?)D)?(?:T(?:(?P<h>\d+(?:\.\d+)?)H)?(?:(?P<m>\d+(?:\.\d+)?)M)?"
                  r"(?:(?P<s>\d+(?:\.\d+)?)S)?)?$")  # fmt: skip
_TOKEN = re.compile(r"\d+(?:\.\d+)?|[a-z]+")
_FILLER = {"for", "and", "of", "about", "around", "wait", "please", "just", "another", "more", "the", "me"}
_UNIT_WORD = r"(?:ms|milliseconds?|s|secs?|seconds?|m|mins?|minutes?|h|hrs?|hours?)\b"


def parse_duration_s(text: str | None) -> float | None:
    """Seconds in ``text``, or ``None`` when it holds no clear positive duration."""
    if not text or not isinstance(text, str):
        return None
    text = text.strip()
    iso = _ISO.match(text.upper())
    if iso and any(iso.groupdict().values()):
        parts = {k: float(v) if v else 0.0 for k, v in iso.groupdict().items()}
        return _positive(parts["d"] * 86400 + parts["h"] * 3600 + parts["m"] * 60 + parts["s"])
    if re.search(r"-\s*\d", text):
        return None  # a negative duration
    words = " " + re.sub(r"(?<=[a-z])-(?=[a-z])", " ", text.lower()) + " "
    words = re.sub(r"\band an? half\b", " plushalf ", words)  # "one and a half minutes", "a minute and a half"
    words = re.sub(r"\bhalf an?\b", " 0.5 ", words)  # "half a minute", "half an hour"
    words = re.sub(r"\ban?\s+(?=" + _UNIT_WORD + ")", " 1 ", words)  # "a minute"
    words = re.sub(r"(\d)(?=[a-z])", r"\1 ", words)  # "30s", "2min"
    return _positive(_tokens_to_seconds(_TOKEN.findall(words)))


def _positive(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) and value > 0.0 else None


def _tokens_to_seconds(tokens: list[str]) -> float | None:
    """Sum of ``<number> <unit>`` groups; a trailing bare number is seconds; unknown words fail."""
    total, number, last_unit_s, used = 0.0, None, None, False
    for tok in tokens:
        if tok in _FILLER or tok in ("a", "an"):
            continue
        if tok == "plushalf":
            if number is not None:
                number += 0.5
            elif last_unit_s is not None:
                total += 0.5 * last_unit_s
            else:
                return None
            continue
        if tok in _UNITS_S:
            if number is None:
                return None
            total += number * _UNITS_S[tok]
            number, last_unit_s, used = None, _UNITS_S[tok], True
            continue
        value = _number(tok)
        if value is None:
            return None
        number = value if number is None else _combine(number, value)
    if number is not None:
        total, used = total + number, True
    return total if used else None


def _number(tok: str) -> float | None:
    if tok[0].isdigit():
        return float(tok)
    if tok in _SMALL:
        return float(_SMALL[tok])
    if tok in _TENS:
        return float(_TENS[tok])
    return None


def _combine(current: float, value: float) -> float:
    """"twenty" + "five" -> 25; two numbers in a row otherwise are not a duration."""
    if current % 10 == 0 and current >= 20 and value < 10:
        return current + value
    return math.nan
