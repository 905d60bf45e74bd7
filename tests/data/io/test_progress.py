"""The one progress bar (mmcd_data.io.progress): the switch, a config's own `on`, and the bar
around an engine map."""

from mmcd_data.io import progress
from mmcd_data.io.engine import map_unordered


def test_a_config_s_own_switch_wins_over_the_commands():
    with progress.shown(False):
        assert not progress.bar(desc="x", unit="trial", on=True).disable
    with progress.shown(True):
        assert progress.bar(desc="x", unit="trial", on=False).disable
        assert not progress.bar(desc="x", unit="trial").disable
        assert progress.bar(desc="x", unit="trial", here=False).disable


def _double(x: int) -> int:
    return 2 * x


def test_a_bar_around_an_engine_map_ticks_once_per_result_and_closes():
    items = [1, 2, 3]
    with progress.shown(True):
        bar = progress.bar(map_unordered(_double, items, 1), total=len(items), desc="x", unit="t")
        got = sorted(done.get() for done in bar)
    assert got == [2, 4, 6]
    assert bar.n == len(items) and bar.disable  # tqdm disables a bar once it is closed
