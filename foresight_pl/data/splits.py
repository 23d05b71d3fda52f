"""Deterministic evaluation splits: 3 folds stratified by label and task, or one round per policy.

In round r of the default split (`by="label_task"`), fold r is the test set and the episodes of the other
folds are split 6:1:1 into train / val / calib, again stratified by (label, task). With `by="policy"`
(cross-policy transfer) there is one round per policy: round r tests on every episode of the r-th policy
(sorted by name) and trains / validates / calibrates on the episodes of all other policies (6:1:1).

Train-only tasks (`train_only_tasks`): the episodes of those tasks are in the train part of every round and
never in val, calib or test (their `folds` value is TRAIN_ONLY): rollouts of other tasks on the same robot
that help a detector learn what failure looks like, while every reported number and every band rests on the
tasks under test alone (docs/evaluation.md, "Pooling rollouts of other tasks").
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.data.io import write_json_atomic
from foresight_pl.data.schema import EpisodeRecord, ShardIndex
from foresight_pl.errors import ConfigError, DataError

PARTS = ("train", "val", "calib", "test")
SPLITS_FILE = "splits.json"
SPLITS_FORMAT = "foresight-splits"
BY = ("label_task", "policy")
TRAIN_ONLY = -1  # the `folds` value of a train-only episode: in every round's train part, never tested


@dataclass
class Splits:
    """The episode ids of every part of every round, plus how they were made."""

    by: str
    seed: int
    ratios: tuple[int, int, int]  # train : val : calib inside the non-test episodes
    fold_names: list[str]  # label_task: "0".."n-1"; policy: the policy tested in each round
    folds: dict[str, int]  # episode id -> the round in which it is a test episode (TRAIN_ONLY: none)
    rounds: list[dict[str, list[str]]] = field(default_factory=list)  # round -> part -> sorted ids
    dataset: str | None = None

    @property
    def num_rounds(self) -> int:
        """Number of rounds (= folds, or = policies for a cross-policy split)."""
        return len(self.rounds)

    def episodes(self, round: int, part: str) -> list[str]:
        """Sorted episode ids of one part ("train", "val", "calib" or "test") of one round."""
        if part not in PARTS:
            raise ConfigError(f"split part: expected one of {PARTS}, found {part!r}")
        if not 0 <= round < self.num_rounds:
            raise ConfigError(f"split round: expected 0..{self.num_rounds - 1}, found {round}")
        return list(self.rounds[round][part])

    def train_only(self) -> list[str]:
        """Sorted ids of the train-only episodes (other tasks' rollouts that every round trains on)."""
        return sorted(e for e, f in self.folds.items() if f == TRAIN_ONLY)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict in the on-disk layout."""
        return {
            "format": SPLITS_FORMAT,
            "version": 1,
            "dataset": self.dataset,
            "by": self.by,
            "seed": self.seed,
            "ratios": list(self.ratios),
            "fold_names": self.fold_names,
            "rounds": [{"test_fold": self.fold_names[r], **parts} for r, parts in enumerate(self.rounds)],
            "folds": dict(sorted(self.folds.items())),
        }

    def to_path(self, path: str | os.PathLike) -> Path:
        """Write splits.json (into a directory, or to a file path ending in .json); returns the file."""
        return write_json_atomic(_splits_file(path), self.to_dict())

    @classmethod
    def from_path(cls, path: str | os.PathLike) -> Splits:
        """Read and check splits.json (a file, or a shard directory holding one); DataError if bad."""
        file = _splits_file(path)
        if not file.is_file():
            raise DataError(f"{file}: no splits file (make one with `foresight data split DIR`)")
        try:
            text = file.read_text()
        except OSError as err:
            raise DataError(f"{file}: not readable: {err}") from None
        return cls.from_text(text, str(file))

    @classmethod
    def from_text(cls, text: str | bytes, file: str = SPLITS_FILE) -> Splits:
        """Parse and check the JSON text of a splits file (`file` names it in errors); DataError if bad."""
        try:
            raw = json.loads(text)
            if raw.get("format") != SPLITS_FORMAT:
                raise DataError(f"{file}: format: expected {SPLITS_FORMAT!r}, found {raw.get('format')!r}")
            splits = cls(
                by=raw["by"],
                seed=int(raw["seed"]),
                ratios=tuple(raw["ratios"]),  # type: ignore[arg-type]
                fold_names=list(raw["fold_names"]),
                folds={str(k): int(v) for k, v in raw["folds"].items()},
                rounds=[{p: list(r[p]) for p in PARTS} for r in raw["rounds"]],
                dataset=raw.get("dataset"),
            )
        except DataError:
            raise
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            raise DataError(f"{file}: not a valid splits file: {type(err).__name__}: {err}") from None
        splits.check(str(file))
        return splits

    def check(self, where: str = SPLITS_FILE) -> None:
        """Parts of a round are disjoint and cover every episode; test episodes match `folds`."""
        everyone, train_only = set(self.folds), set(self.train_only())
        for r, parts in enumerate(self.rounds):
            ids = [i for p in PARTS for i in parts[p]]
            if len(ids) != len(set(ids)):
                dup = sorted({i for i in ids if ids.count(i) > 1})[:5]
                raise DataError(f"{where}: round {r}: parts overlap (episodes {dup} appear twice)")
            if set(ids) != everyone:
                unknown = sorted(set(ids) - everyone)
                missing = sorted(everyone - set(ids))
                detail = []
                if unknown:
                    part = next(p for p in PARTS if unknown[0] in parts[p])
                    detail.append(f"{len(unknown)} not in its folds, e.g. {unknown[0]!r} in part {part}")
                if missing:
                    detail.append(f"{len(missing)} of its folds in no part, e.g. {missing[0]!r}")
                raise DataError(
                    f"{where}: round {r}: parts cover {len(set(ids))} episodes, expected {len(everyone)} "
                    f"({'; '.join(detail)})"
                )
            if set(parts["test"]) != {e for e, f in self.folds.items() if f == r}:
                raise DataError(f"{where}: round {r}: test episodes differ from the fold assignment")
            misplaced = sorted(train_only - set(parts["train"]))
            if misplaced:
                raise DataError(
                    f"{where}: round {r}: {len(misplaced)} train-only episode(s) (fold {TRAIN_ONLY}) outside "
                    f"the train part, e.g. {misplaced[0]!r}"
                )

    def check_against(self, index: ShardIndex) -> None:
        """The splits must be of exactly the episodes of this index; DataError otherwise."""
        mine, theirs = set(self.folds), set(index.episode_ids)
        if mine != theirs:
            raise DataError(
                f"splits.json has {len(mine)} episodes, index.json {len(theirs)}: "
                f"{len(mine - theirs)} only in the splits, {len(theirs - mine)} only in the index "
                "(re-run `foresight data split`)"
            )


def _splits_file(path: str | os.PathLike) -> Path:
    p = Path(path)
    return p if p.suffix == ".json" else p / SPLITS_FILE


def _stratified_order(records: Sequence[EpisodeRecord], rng: np.random.Generator) -> list[EpisodeRecord]:
    """Episodes grouped by (label, task), each group shuffled: dealing this list out spreads every group."""
    strata: dict[tuple[int, str], list[EpisodeRecord]] = {}
    for rec in sorted(records, key=lambda e: e.episode_id):  # ids, not index order, decide the result
        strata.setdefault((rec.label, rec.task), []).append(rec)
    order: list[EpisodeRecord] = []
    for key in sorted(strata):
        group = strata[key]
        order += [group[i] for i in rng.permutation(len(group))]
    return order


def quotas(n: int, weights: Sequence[float]) -> list[int]:
    """Largest-remainder apportionment of n items to parts with the given weights (sums to n)."""
    total = float(sum(weights))
    exact = [n * w / total for w in weights]
    base = [int(np.floor(x)) for x in exact]
    for i in sorted(range(len(weights)), key=lambda i: (base[i] - exact[i], i))[: n - sum(base)]:
        base[i] += 1
    return base


def deal(n: int, weights: Sequence[float]) -> list[int]:
    """Part index for each of n positions: meets the quotas exactly and spreads every part evenly over the list."""
    q = quotas(n, weights)
    counts = [0] * len(q)
    out = []
    for i in range(n):
        # the part furthest behind its proportional share of the first i+1 positions goes next
        p = max(range(len(q)), key=lambda p: (q[p] * (i + 1) / n - counts[p], -p))
        counts[p] += 1
        out.append(p)
    return out


def make_splits(
    index: ShardIndex,
    n_folds: int = 3,
    seed: int = 0,
    by: str = "label_task",
    ratios: tuple[int, int, int] = (6, 1, 1),
    train_only_tasks: Sequence[str] = (),
) -> Splits:
    """Deterministic splits from (episode ids, labels, tasks, policies, seed); see the module docstring."""
    if by not in BY:
        raise ConfigError(f"split by: expected one of {BY}, found {by!r}")
    if len(ratios) != 3 or min(ratios) <= 0:
        raise ConfigError(f"split ratios: expected three positive numbers train:val:calib, found {ratios}")
    records, extra = _without_train_only(list(index.episodes), train_only_tasks)
    rng = np.random.default_rng(seed)
    order = _stratified_order(records, rng)
    if by == "label_task":
        if n_folds < 2:
            raise ConfigError(f"n_folds: expected at least 2, found {n_folds}")
        if len(records) < n_folds:
            raise DataError(f"split: {len(records)} episodes cannot fill {n_folds} folds")
        fold_of = {rec.episode_id: f for rec, f in zip(order, deal(len(order), [1] * n_folds))}
        fold_names = [str(f) for f in range(n_folds)]
    else:
        fold_names = sorted({rec.policy for rec in records})
        if len(fold_names) < 2:
            raise DataError(f"split by policy: expected episodes of at least 2 policies, found {fold_names}")
        fold_of = {rec.episode_id: fold_names.index(rec.policy) for rec in records}
    rounds = []
    for r in range(len(fold_names)):
        rest = [rec for rec in order if fold_of[rec.episode_id] != r]
        parts: dict[str, list[str]] = {p: [] for p in PARTS}
        for rec, p in zip(rest, deal(len(rest), ratios)):
            parts[PARTS[p]].append(rec.episode_id)
        parts["test"] = [rec.episode_id for rec in order if fold_of[rec.episode_id] == r]
        parts["train"] += extra  # the other tasks' rollouts: trained on in every round, never tested
        rounds.append({p: sorted(ids) for p, ids in parts.items()})
    fold_of.update({e: TRAIN_ONLY for e in extra})
    splits = Splits(
        by=by,
        seed=seed,
        ratios=tuple(ratios),  # type: ignore[arg-type]
        fold_names=fold_names,
        folds=fold_of,
        rounds=rounds,
        dataset=index.dataset,
    )
    splits.check()
    return splits


def _without_train_only(records: list[EpisodeRecord], tasks: Sequence[str]) -> tuple[list[EpisodeRecord], list[str]]:
    """Split the episodes into those to deal into folds and the ids of the train-only tasks' episodes."""
    if not tasks:
        return records, []
    present, wanted = sorted({rec.task for rec in records}), set(tasks)
    unknown = sorted(wanted - set(present))
    if unknown:
        raise DataError(f"split --train-only-tasks: tasks {unknown} have no episodes; the data's tasks are {present}")
    kept = [rec for rec in records if rec.task not in wanted]
    if not kept:
        raise DataError(
            f"split --train-only-tasks: {sorted(tasks)} are all the data's tasks; at least one task must be tested"
        )
    return kept, sorted(rec.episode_id for rec in records if rec.task in wanted)
