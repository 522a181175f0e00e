"""The monitor's hostile-input tables against an older tree of bfly (issue 24, bugs 2 and 6):
what its `MonitorState` did with each malformed message and bad row of
`tests/tools/test_monitor_hostile.py`, and a since-poll with 20,000 fake robots.

    git archive e7f2ca7 | (mkdir -p /tmp/old && tar -x -C /tmp/old)
    .venv/bin/python scripts/monitor_before_fix.py /tmp/old

The tables and the message builder come from this tree; `tools.monitor` from OLD.
"""
from __future__ import annotations

import importlib.util
import sys
import time
import types
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(old: str) -> int:
    sys.path.insert(0, old)
    import firmware_py.stream as fs
    import tools.monitor as M
    assert M.__file__.startswith(old), M.__file__
    fs.stream_tag = getattr(fs, "stream_tag", lambda *a: b"")        # for the tables' import
    mh = _load("tools.monitor_hostile", HERE / "tools/monitor_hostile.py")
    sys.modules["tools.monitor_hostile"] = mh
    mi = types.ModuleType("tools.monitor_input")
    mi.MAX_TRACKS = 256
    sys.modules["tools.monitor_input"] = mi
    t = _load("tables", HERE / "tests/tools/test_monitor_hostile.py")
    raised = accepted = 0
    for name, payload, _ in t.MALFORMED:
        st = M.MonitorState()
        try:
            ok = st.on_message("bfly/lab/0/telemetry", payload)
            accepted += bool(ok)
            res = f"returned {ok}, rejected {st.rejected}"
        except Exception as exc:
            raised += 1
            res = f"RAISED {type(exc).__name__}"
        print(f"{name:28s} {res}")
    print(f"malformed messages: {raised} raised, {accepted} accepted of {len(t.MALFORMED)}")
    nc = len(t.STREAM_COLUMNS)
    for name, tv, _ in t.BAD_ROWS:
        st = M.MonitorState()
        bad = "[" + ",".join([tv] + ["0"] * (nc - 1)) + "]"
        body = t._msg().replace(b'"rows": []', f'"rows": [{bad}]'.encode())
        try:
            st.on_message("bfly/lab/0/telemetry", body)
            tr = st.tracks.get(("lab", 0))
            res = f"rows kept {len(tr.rows) if tr else 0}"
        except Exception as exc:
            res = f"RAISED {type(exc).__name__}"
        print(f"row with t = {name:10s} {res}")
    st = M.MonitorState()
    for i in range(20_000):
        st.on_message(f"bfly/evil/{i}/telemetry", mh.message(i, mh.rows_at(1.0, 1), {"state": "ACTIVE"}))
    s0 = st.snapshot()
    t0 = time.perf_counter()
    again = st.snapshot(s0["seq"])
    print(f"20,000 robots: {len(st.tracks)} tracks, a since-poll {time.perf_counter() - t0:.3f} s "
          f"with {len(again['robots'])} robots in it")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1]))
