"""What a demonstration lost, in words: the loss counters of the services' health (rejected, dropped, cut,
bridged samples) turned into lines a person reads (`intap teach`, `graph/final` warnings, the page)."""

from __future__ import annotations

from collections.abc import Mapping

#: counter prefixes that count something lost or worked around (a stream's `time_jumps` are not: samples lost on
#: the way, which the segmenter reports where they matter, as `gaps_bridged`)
LOSS_PREFIXES: tuple[str, ...] = ("rejected.", "dropped.", "errors.", "gaps_bridged", "clock_restarts",
                                  "demos_stream_stopped", "demos_cut_by_restart", "demos_failed",
                                  "final_without_samples")


def loss_counts(before: Mapping[str, int], after: Mapping[str, int]) -> dict[str, int]:
    """The loss counters that grew from `before` to `after` (health `counters` maps), by how much."""
    return {k: int(v) - int(before.get(k, 0)) for k, v in sorted(after.items())
            if k.startswith(LOSS_PREFIXES) and int(v) > int(before.get(k, 0))}


def _n(n: int, what: str) -> str:
    return f"{n} {what}{'s' if n != 1 else ''}"


#: why a sample of a stream was rejected (`rejected.<key>.<why>`), in words
REJECTED_WHY: dict[str, str] = {
    "time_behind": "rejected: time behind the stream's (out of order or repeated)",
    "time_ahead": "rejected: time far ahead of the stream's",
    "segmenter": "refused by the segmenter (out of order within the demonstration)",
    "full": "not stored: the demonstration's buffer was full",
}
#: other loss counters: (the text for one, the text for several)
OTHER: dict[str, tuple[str, str]] = {
    "dropped.queue_full": ("sample or query dropped: the service's worker fell behind",
                           "samples or queries dropped: the service's worker fell behind"),
    "gaps_bridged": ("gap in the samples bridged by linear interpolation",
                     "gaps in the samples bridged by linear interpolation"),
    "clock_restarts": ("restart of the robot's clock: a demonstration open then was cut there",
                       "restarts of the robot's clock: a demonstration open then was cut there"),
    "demos_stream_stopped": ("demonstration closed at its last sample: the sensor stream stopped",
                             "demonstrations closed at their last sample: the sensor stream stopped"),
    "demos_cut_by_restart": ("recording cut by a restart of the robot's clock: its samples end there",
                             "recordings cut by a restart of the robot's clock: their samples end there"),
    "demos_failed": ("demonstration that could not be segmented", "demonstrations that could not be segmented"),
    "final_without_samples": ("demonstration stored without samples (none were buffered)",
                              "demonstrations stored without samples (none were buffered)"),
    "dropped.unfinished_demo": ("recorded demonstration dropped: no final graph came for it",
                                "recorded demonstrations dropped: no final graph came for them"),
}


def describe_loss(counter: str, n: int) -> str:
    """One loss counter and its count in words."""
    if counter in OTHER:
        return f"{n} {OTHER[counter][n != 1]}"
    head, _, rest = counter.partition(".")
    if head == "rejected":
        key, _, why = rest.rpartition(".")
        if why in REJECTED_WHY:
            return f"{_n(n, key + ' sample')} {REJECTED_WHY[why]}"
        return f"{_n(n, rest + ' message')} rejected as invalid (see the service's log)"
    if head == "errors":
        return f"{_n(n, 'internal error')} in {rest} (see the service's log)"
    return f"{counter}: {n}"


def describe_losses(counts: Mapping[str, int]) -> list[str]:
    """Each grown loss counter (`loss_counts`) in words."""
    return [describe_loss(k, n) for k, n in counts.items()]
