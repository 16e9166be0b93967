"""The named seed ranges of the twin tasks, kept apart so no checkpoint is selected or scored on the episodes it
was trained on (or selected on).

- collection: from ``COLLECT_SEED`` (0, ``envs/collect.py --seed``); the demonstrations are the first
  successful episodes, so a file of N demos uses seeds 0 .. its ``num_attempts`` - 1
- validation: from ``VALID_SEED`` (200 000), the trainer's evaluation callback that selects the checkpoint
- final evaluation: from ``EVAL_SEED`` (100 000), ``e3flow eval`` and the default job's report
"""

from __future__ import annotations

COLLECT_SEED = 0
EVAL_SEED = 100_000
VALID_SEED = 200_000


def _shared(a, b):
    """Seeds in both a and b, sorted; ranges are compared by their bounds, never expanded."""
    if isinstance(a, range) and isinstance(b, range) and a.step == b.step == 1:
        return range(max(a.start, b.start), min(a.stop, b.stop))
    if isinstance(b, range):
        a, b = b, a
    if isinstance(a, range):  # membership in a range is O(1)
        return sorted({int(s) for s in b if s in a})
    return sorted(set(map(int, a)) & set(map(int, b)))


def check_disjoint(collect_seeds, valid_seeds, eval_seeds) -> None:
    """Raise ValueError naming every pair of the three seed sets (iterables of ints; ranges are not expanded)
    that share seeds, with how many and the first one."""
    sets = {"collection": collect_seeds, "validation": valid_seeds, "evaluation": eval_seeds}
    sets = {k: v if isinstance(v, range) else list(v) for k, v in sets.items()}
    names, clashes = list(sets), []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            common = _shared(sets[a], sets[b])
            if common:
                clashes.append(f"{a} and {b} seeds overlap ({len(common)} shared, the first {common[0]})")
    if clashes:
        raise ValueError("; ".join(clashes))
