"""The two-log view without a browser (docs/viewer.md "Two runs side by side"): the landmark
correspondence and the disagreement list on small hand-made assignments, and on logs of
``bpda-gmm`` and ``nn`` over a shortened ``sim:clutter`` written by ``bpda-slam run``,
checked against the count computed from the two result exports alone; identical logs give
an empty list; logs of different inputs are refused (``serve_pair`` raises and stops its
server); the metrics difference is neutral when it is zero or negligible; and a real
``serve_pair`` server answers a protocol client with the pair's panel."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers.compare_logs import PAIR_SPEC, expected_disagreements, run_logs

from bpda_slam.viewer.compare import (
    PairError,
    SortBy,
    build_comparison,
    check_same_inputs,
    correspondence,
    disagreeing,
    input_identity,
    serve_pair,
)
from bpda_slam.viewer.compare_diff import Disagreement, Side, sort_disagreements
from bpda_slam.viewer.compare_panel import NEUTRAL, delta_color


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return run_logs(PAIR_SPEC, tmp_path_factory.mktemp("pair"))


@pytest.fixture(scope="module")
def other_inputs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """nn on the same world with another seed: other detections, same length and classes."""
    spec = PAIR_SPEC + "&seed=2"
    return run_logs(spec, tmp_path_factory.mktemp("other"), ("nn",))["nn"]


# ----------------------------------------------------------------------------- pure parts


def test_correspondence_and_disagreements_by_hand() -> None:
    # A: landmarks 1 (d0, d1, d2), 2 (d3, d4); d5 rejected. B renumbers them 7 and 9, puts
    # d2 into 9 (a different association), starts 11 for d4 and keeps d5 in 12.
    a = {(0, 0): 1, (0, 1): 1, (1, 0): 1, (1, 1): 2, (2, 0): 2, (2, 1): None}
    b = {(0, 0): 7, (0, 1): 7, (1, 0): 9, (1, 1): 9, (2, 0): 11, (2, 1): 12}
    corr = correspondence(a, b)
    assert dict(corr.a_to_b) == {1: 7, 2: 9} and dict(corr.b_to_a) == {7: 1, 9: 2}
    assert corr.shared[(1, 7)] == 2 and corr.shared[(2, 9)] == 1
    assert disagreeing(a, b, corr) == [(1, 0), (2, 0), (2, 1)]
    assert disagreeing(a, a, correspondence(a, a)) == []
    # a detection only one run has (missing in the other) counts as held by no landmark
    assert disagreeing({(0, 0): 1}, {}, correspondence({(0, 0): 1}, {})) == [(0, 0)]
    assert disagreeing({(0, 0): None}, {}, correspondence({}, {})) == []


def test_sorting_by_weight_difference() -> None:
    def item(frame: int, wa: float, wb: float) -> Disagreement:
        return Disagreement(frame, 0, Side("existing", 1, wa, 1), Side("new", 2, wb, 2), None)

    items = [item(5, 0.9, 0.8), item(1, 0.2, 0.9), item(3, math.nan, 0.5)]
    assert [d.frame for d in sort_disagreements(items, SortBy.FRAME)] == [1, 3, 5]
    assert [d.frame for d in sort_disagreements(items, SortBy.WEIGHT)] == [1, 3, 5]
    assert items[2].weight_delta == 0.5  # a rejected detection gave no weight


def test_metric_difference_colours() -> None:
    assert delta_color(0.1, 0.1, -1) == NEUTRAL
    assert delta_color(0.5, 0.5 - 4.68e-12, -1) == NEUTRAL  # below 1e-9 relative
    assert delta_color(0.5, 0.4, -1) != NEUTRAL and delta_color(0.5, 0.4, -1) == "#1e8449"
    assert delta_color(0.5, 0.4, +1) == "#c0392b"
    assert delta_color(3.0, 4.0, 0) == NEUTRAL


# ----------------------------------------------------------------------------- real logs


def test_disagreements_of_two_strategies_match_the_exports(logs: dict[str, Path]) -> None:
    a, b = logs["bpda-gmm"], logs["nn"]
    expected, corr, pairs = expected_disagreements(a.with_suffix(".json"), b.with_suffix(".json"))
    c = build_comparison(a, b)
    assert expected >= 10, "the world is too short to show the strategies differ"
    assert len(c.items) == expected
    assert c.final and c.detections == len(pairs)
    # every entry names the landmarks the exports give, and they do not correspond
    for d in c.items:
        fa, fb = pairs[d.key]
        assert (d.a.final, d.b.final) == (fa, fb)
        assert fa is None or fb is None or corr.get(fa) != fb
        assert d.counterpart == (None if fa is None else c.correspondence.a_to_b.get(fa))
        assert d.a.decision in ("existing", "new") and d.b.decision in ("existing", "new")
        assert 0.0 <= d.a.weight <= 1.0 and 0.0 <= d.b.weight <= 1.0
    # the module's correspondence is as good a matching as the one computed here
    assert sum(c.correspondence.shared.values()) == sum(
        sum(1 for k, (x, y) in pairs.items() if x == i and y == j) for i, j in corr.items()
    )
    # the other way round: the same detections, A and B swapped
    back = build_comparison(b, a)
    assert len(back.items) == expected
    assert {d.key for d in back.items} == {d.key for d in c.items}


def test_identical_logs_agree_everywhere(logs: dict[str, Path], tmp_path: Path) -> None:
    a = logs["nn"]
    copy = tmp_path / "copy.mcap"
    shutil.copyfile(a, copy)
    for other in (a, copy):
        c = build_comparison(a, other)
        assert c.items == () and c.detections > 0
        assert len(c.correspondence.a_to_b) == c.landmarks_a == c.landmarks_b


def test_logs_of_different_inputs_are_refused(
    logs: dict[str, Path], other_inputs: Path, tmp_path: Path
) -> None:
    from bpda_slam.viewer.server import start_server

    a = logs["bpda-gmm"]
    with pytest.raises(ValueError) as info:
        check_same_inputs(input_identity(a), input_identity(other_inputs))
    text = str(info.value)
    assert str(a) in text and str(other_inputs) in text
    assert "not runs of the same inputs" in text and "first differ at frame 0" in text
    # through serve_pair: a ValueError (PairError) naming both files, and the server stopped
    server = start_server("127.0.0.1", 0, "test")
    port = int(server.get_port())
    with pytest.raises(PairError) as info:
        serve_pair(a, other_inputs, server=server, block=False, announce=False)
    assert str(a) in str(info.value) and str(other_inputs) in str(info.value)
    import socket

    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", port), timeout=1):
        pass
    # a different length, and a file that is not a run log
    short = run_logs("sim:clutter?frames=40", tmp_path / "short", ("nn",))["nn"]
    with pytest.raises(ValueError, match="150 and 40 input frames"):
        build_comparison(a, short)
    from bpda_slam.datasets.registry import open_dataset
    from bpda_slam.datasets.scenario import write_scenario

    scenario = write_scenario(open_dataset("sim:office?frames=5"), tmp_path / "scen.mcap")
    with pytest.raises(ValueError, match=r"not a bpda-slam run log; a pair is two run logs"):
        build_comparison(scenario, a)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    with pytest.raises(ValueError, match=r"junk\.mcap"):
        serve_pair(a, junk, port=0, block=False, announce=False)


def test_serve_pair_shows_the_pair_to_a_client(logs: dict[str, Path]) -> None:
    from bpda_slam.viewer.compare_panel import PairSession
    from bpda_slam.viewer.protocol_client import ProtocolClient

    a, b = logs["bpda-gmm"], logs["nn"]
    handle = serve_pair(a, b, port=0, block=False, announce=False)
    try:
        with ProtocolClient(handle.port):
            (session,) = handle.app.wait_for_clients(1)
            assert isinstance(session, PairSession)
            assert session.ready.wait(60) and session.worker.idle(30)
            assert session.ghost is handle.app.ghost_variant
            assert session.ghost.model.path == b
            items = handle.app.comparison.items
            assert len(session.cmp_list.options) == len(items) + 1
            # jump to the second entry by weight difference: its frame, both inspectors
            session.worker.post(lambda: session._fill_list(SortBy.WEIGHT))
            for _ in range(2):
                session.worker.post(lambda: session._jump_pair("next ▶"))
            assert session.worker.idle(30)
            d = sort_disagreements(items, SortBy.WEIGHT)[1]
            assert session.worker.drawn == d.frame and session.selection == d.key
            html = session.cmp_html.content
            assert 'id="bpda-cmp-a"' in html and 'id="bpda-cmp-b"' in html
            assert 'id="bpda-a-assoc-table"' in html and 'id="bpda-b-assoc-table"' in html
            assert f"Frame {d.frame} · detection #{d.index}" in html
            # B's choice is drawn from the detection to B's landmark
            seg = np.asarray(session._b_choice.handle.points) if session._b_choice.handle else []
            assert d.b.chosen is None or len(seg) == 1
            # the ghost layer says which run it is, the metrics table has both runs
            assert session.layer_boxes["ghost"].label == "Run B (ghost)"
            assert "Δ (B − A)" in session.cmp_metrics.content
    finally:
        handle.stop()
