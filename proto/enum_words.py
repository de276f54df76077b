"""Enum choices of the job spec spelled as words (the CLIs' and the SDK's), one lookup for all of them."""

from __future__ import annotations

from collections.abc import Mapping


def word_of(value: int, words: Mapping[str, int], unspecified: str, what: str) -> str:
    """The word of enum ``value`` in ``words`` (word -> number); 0 (UNSPECIFIED) reads as ``unspecified``.
    ValueError naming ``what`` for a number no word stands for."""
    if value == 0:
        return unspecified
    for word, number in words.items():
        if number == value:
            return word
    raise ValueError(f"unknown {what} {value!r}; choose one of {', '.join(words)}")
