"""Bad data items: replaced in training, dropped in evaluation, named once, counted per epoch.

A long run must survive one truncated image or one crop box outside its image. What goes wrong
is a ``ValueError`` whose message starts with the file (``mirage_gsd.io``, annotations, the view
renderer), so:

* training (:func:`load_or_replace`): the item is replaced by the next readable item of the same
  dataset (a deterministic choice: the batch keeps its size and every rank its step count, which
  DDP needs), and the item carries the messages in ``item["skipped"]``;
* evaluation (:func:`load_or_mark`): the item is marked unreadable, :func:`drop_unreadable` leaves
  it out of the batch, and the instance is not scored (as ``score`` skips it);
* :class:`SkipLog` (in the main process, fed by the datamodule from each batch) names each bad
  item the first time it is met and prints one summary per epoch and stage.
"""

from __future__ import annotations

import sys
from collections import defaultdict
from collections.abc import Callable

#: consecutive unreadable items before training gives up (a folder of bad files is not "one bad item")
MAX_REPLACEMENTS = 16
UNREADABLE = "unreadable"


def load_or_replace(load: Callable[[int], dict], index: int, length: int) -> dict:
    """``load(index)``, or the first readable item after it (wrapping), with ``item["skipped"]``
    listing the messages of the unreadable ones."""
    skipped: list[str] = []
    for step in range(min(length, MAX_REPLACEMENTS)):
        try:
            item = load((index + step) % length)
        except ValueError as err:
            skipped.append(str(err))
            continue
        item["skipped"] = skipped
        return item
    raise ValueError(f"{len(skipped)} unreadable training items in a row (the first: {skipped[0]})")


def load_or_mark(load: Callable[[int], dict], index: int, item_id: str) -> dict:
    """``load(index)``, or a placeholder that :func:`drop_unreadable` removes, naming the problem."""
    try:
        item = load(index)
    except ValueError as err:
        return {UNREADABLE: True, "id": item_id, "skipped": [f"{item_id}: {err}"]}
    item["skipped"] = []
    return item


def drop_unreadable(items: list[dict]) -> tuple[list[dict], list[str]]:
    """The readable items, and every skip message the batch carries."""
    messages = [message for item in items for message in item.get("skipped", ())]
    return [item for item in items if not item.get(UNREADABLE)], messages


class SkipLog:
    """Names each bad item once (per process) and counts skips per stage until :meth:`summarize`."""

    def __init__(self, rank: int = 0):
        self.rank = rank
        self._named: set[str] = set()
        self._counts: dict[str, int] = defaultdict(int)
        self._distinct: dict[str, set[str]] = defaultdict(set)
        self._standing: dict[str, list[str]] = defaultdict(list)  # found at setup: part of every summary

    def _say(self, text: str) -> None:
        prefix = f"[rank {self.rank}] " if self.rank else ""
        print(f"{prefix}{text}", file=sys.stderr, flush=True)

    def record(self, stage: str, messages: list[str]) -> None:
        """Skips met in one batch of ``stage`` (``train``, ``val``, ``test``)."""
        for message in messages:
            self._counts[stage] += 1
            self._distinct[stage].add(message)
            if message not in self._named:
                self._named.add(message)
                self._say(f"skipped a bad {stage} item: {message}")

    def record_standing(self, stage: str, message: str, announce: bool = True) -> None:
        """A bad item found before the run (a crop box outside its image): left out of every epoch."""
        self._standing[stage].append(message)
        if announce and message not in self._named:
            self._named.add(message)
            self._say(f"skipped a bad {stage} item: {message}")

    def summary(self, stage: str) -> str | None:
        """One line for ``stage`` (None when nothing was skipped)."""
        standing = self._standing.get(stage, [])
        count = self._counts.get(stage, 0)
        if not standing and not count:
            return None
        names = sorted(self._distinct.get(stage, set())) + standing
        shown = "; ".join(names[:3]) + (f"; ... ({len(names) - 3} more)" if len(names) > 3 else "")
        return (f"{stage}: {count + len(standing)} bad item(s) skipped "
                f"({len(names)} distinct): {shown}")

    def summarize(self, stage: str, epoch: int | None = None) -> str | None:
        """Print :meth:`summary` (with the epoch) and start counting the next epoch afresh."""
        line = self.summary(stage)
        if line is not None:
            self._say(line if epoch is None or stage != "train" else f"epoch {epoch} {line}")
        self._counts.pop(stage, None)
        self._distinct.pop(stage, None)
        return line
