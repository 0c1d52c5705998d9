"""The benchmark's budget tracks: how much a learner may train on a task, and where it is scored.

A :class:`Track` fixes a learner's training budget on every task (a multiple of the task's own
:attr:`~consensus_env.benchmark.Task.budget`), the points of its learning curve (validation ``S`` on
the task's first :attr:`Track.validation_count` validation seeds at log-spaced agent-step counts,
the last one the budget) and the training seeds a table reports. Like a task, a track is frozen and
versioned; :meth:`Track.definition_hash` covers it.

==========================  ==========  ========================================================
track                       budget      what it measures
==========================  ==========  ========================================================
``sample-efficiency-v1``    1x          the v1 budget (200k agent-steps; 300k on 100 agents)
``large-budget-v1``         20x         4M agent-steps (6M on 100 agents): what a learner reaches
==========================  ==========  ========================================================

Every learned run records its learning curve and its final ``S`` on the test seeds; the report
shows both tracks side by side, so a reader can tell a hard task from a starved learner.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

import numpy as np

from consensus_env.benchmark.tasks import Task
from consensus_env.errors import InvalidParameterError


@dataclass(frozen=True)
class Track:
    """One budget track (module docstring).

    Attributes:
        name, version: the track id is ``f"{name}-v{version}"``.
        summary: what it measures (one line).
        budget_factor: the budget is ``budget_factor * task.budget`` agent-steps.
        curve_points: learning-curve points, log-spaced from ``first_fraction * budget`` to the budget.
        first_fraction: where the curve starts, as a fraction of the budget.
        validation_count: validation seeds each curve point is scored on.
        training_seeds: training seeds ``0 .. training_seeds - 1`` a table reports.
    """

    name: str
    version: int
    summary: str
    budget_factor: float
    curve_points: int = 10
    first_fraction: float = 0.01
    validation_count: int = 32
    training_seeds: int = 5

    @property
    def id(self) -> str:
        return f"{self.name}-v{self.version}"

    def budget(self, task: Task) -> int:
        """Agent-steps a learner trains on ``task``."""
        return round(self.budget_factor * task.budget)

    def curve(self, task: Task) -> list[int]:
        """The learning-curve points on ``task``: ``curve_points`` distinct agent-step counts,
        log-spaced, the last the budget."""
        top = self.budget(task)
        pts = np.geomspace(max(1.0, self.first_fraction * top), top, self.curve_points)
        return sorted({round(float(p)) for p in pts})

    def definition_hash(self) -> str:
        """sha256 (first 16 hex digits) of the canonical JSON of the track's fields."""
        text = json.dumps(asdict(self), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


TRACKS: dict[str, Track] = {
    t.id: t
    for t in (
        Track("sample-efficiency", 1, "the v1 budget: what a learner reaches with 200k agent-steps", 1),
        Track(
            "large-budget",
            1,
            "20x the v1 budget (4M agent-steps; 6M on 100 agents): what a learner reaches",
            20,
        ),
    )
}


def list_tracks() -> list[str]:
    """The ids of the tracks."""
    return list(TRACKS)


def get_track(name: str) -> Track:
    """The track of id ``name`` (``"large-budget-v1"``; the bare name ``"large-budget"`` works too)."""
    if isinstance(name, str):
        for track in TRACKS.values():
            if name in (track.id, track.name):
                return track
    raise InvalidParameterError(f"track: unknown {name!r}; known: {', '.join(TRACKS)}")
