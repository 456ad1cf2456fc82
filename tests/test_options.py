"""Build options: validation, the quality knob and max_cost_overhead."""

from __future__ import annotations

import pytest
from clbvh.service.engine.errors import OptionError
from clbvh.service.engine.options import (
    QUALITY_PRESETS,
    QUALITY_WORST_OVERHEAD,
    BuildOptions,
    resolve_options,
)


@pytest.mark.parametrize("quality", sorted(QUALITY_PRESETS))
def test_quality_presets_set_their_fields(quality: str) -> None:
    options = resolve_options(quality)
    for name, value in QUALITY_PRESETS[quality].items():
        assert getattr(options, name) == value


def test_explicit_options_override_the_preset() -> None:
    assert resolve_options("fast", bins=32).bins == 32
    assert resolve_options("high", method="binned").method == "binned"


def test_no_knob_gives_the_defaults() -> None:
    assert resolve_options() == BuildOptions()
    assert resolve_options("balanced") == BuildOptions()


@pytest.mark.parametrize("budget", [0.0, 0.01, 0.02, 0.05, 1.0])
def test_max_cost_overhead_picks_the_fastest_preset_within_it(budget: float) -> None:
    options = resolve_options(max_cost_overhead=budget)
    chosen = next(name for name, preset in QUALITY_PRESETS.items()
                  if all(getattr(options, k) == v for k, v in preset.items()))
    assert QUALITY_WORST_OVERHEAD[chosen] <= budget
    faster = list(QUALITY_PRESETS)[: list(QUALITY_PRESETS).index(chosen)]
    assert all(QUALITY_WORST_OVERHEAD[name] > budget for name in faster)


@pytest.mark.parametrize("kwargs", [
    {"quality": "best"}, {"max_cost_overhead": -0.1}, {"max_cost_overhead": "x"},
    {"quality": "fast", "max_cost_overhead": 0.1}, {"bins": 1}, {"bins": 257},
    {"method": "exact"}, {"c_trav": 0.0}, {"c_isect": float("nan")}, {"max_leaf_size": 0},
    {"subtree_threshold": -1}, {"adaptive_bins": "yes"},
])
def test_bad_options_raise_option_error(kwargs: dict[str, object]) -> None:
    with pytest.raises(OptionError):
        resolve_options(**kwargs)
