"""Loop-closure records in the run log (docs/loop-closure.md "Records", docs/runlog.md): the
grid world's revisit leaves its candidates and its accepted and reinforced closure on
``/bpda/loop_closures``, valid against the published schema, equal to the run summary's."""

from __future__ import annotations

import json
from pathlib import Path

from jsonschema import Draft202012Validator
from mcap.reader import make_reader
from test_loop_closure_grid import grid_world

from bpda_slam.app.run import run
from bpda_slam.core.config import Config
from bpda_slam.datasets.base import InMemoryDataset
from bpda_slam.datasets.runlog import EVENT_SCHEMAS, LOOP_CLOSURES_TOPIC

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "datasets" / "schemas"


def test_closures_are_logged_with_their_scores(tmp_path: Path) -> None:
    frames, _, _ = grid_world(1)
    ds = InMemoryDataset("grid", ("pole",), frames)
    path = tmp_path / "grid.mcap"
    out = run(ds, Config(), log=path)
    extra = out.summary.extra
    name = EVENT_SCHEMAS[LOOP_CLOSURES_TOPIC]
    schema_bytes = (SCHEMA_DIR / f"{name}.json").read_bytes()
    validator = Draft202012Validator(json.loads(schema_bytes))
    records = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=[LOOP_CLOSURES_TOPIC]):
            assert schema.name == name and schema.data == schema_bytes
            assert channel.message_encoding == "json"
            msg = json.loads(message.data)
            assert not list(validator.iter_errors(msg))
            assert msg["frame"] == message.sequence
            records += msg["records"]
    candidates = [r for r in records if r["kind"] == "candidate"]
    events = [r for r in records if r["kind"] == "event"]
    assert len(candidates) == len(extra["loop_closure_candidates"]) >= 2
    assert [c["outcome"] for c in candidates][-2:] == ["unconfirmed", "accepted"]
    accepted = candidates[-1]
    assert accepted["pairs_true"] == accepted["pairs_known"] == len(accepted["pairs"]) >= 5
    assert accepted["plausibility_d2"] <= accepted["plausibility_max"]
    assert [e["event"] for e in events] == ["accepted", "reinforced"]
    assert events[1]["hits"] > 10 * max(events[1]["misses"], 1)
