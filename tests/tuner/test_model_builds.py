"""Models of several structures built side by side (`tuner.rollout.build_models`,
`prefetch_models`): one build per structure whatever the threads, the same objects after."""

from __future__ import annotations

import threading

from models.scenario import preset
from tuner import rollout
from tuner.rollout import build_models, compiled, model_key, prefetch_models


def _keys() -> list[rollout.ModelKey]:
    base = preset("paper-30m").document() | {"duration_s": 0.5}
    docs = [base, base | {"control_delay_samples": 1}, base | {"control_delay_samples": 2}]
    from models.scenario import scenario_from_document

    return [model_key(scenario_from_document(d), "absmc") for d in docs]


def test_structures_build_side_by_side_once_each(monkeypatch):
    keys = _keys()
    assert len(set(keys)) == 3
    rollout._compiled.cache_clear()
    built: list[rollout.ModelKey] = []
    lock = threading.Lock()
    real = rollout.CompiledModel

    class Counting(real):  # type: ignore[misc, valid-type]
        def __init__(self, key, *a, **kw):
            with lock:
                built.append(key)
            super().__init__(key, *a, **kw)

    monkeypatch.setattr(rollout, "CompiledModel", Counting)
    build_models([*keys, keys[0]])  # a repeated structure is built once
    assert sorted(map(repr, built)) == sorted(map(repr, keys))
    models = [compiled(k) for k in keys]
    assert len(built) == 3 and all(m.key == k for m, k in zip(models, keys, strict=True))
    threads = [threading.Thread(target=compiled, args=(keys[1],)) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(built) == 3  # asked again from four threads: no new build
    rollout._compiled.cache_clear()
    prefetch_models(keys[:2]).result(timeout=600)
    assert len(built) == 5 and compiled(keys[0]) is compiled(keys[0])
    rollout._compiled.cache_clear()
