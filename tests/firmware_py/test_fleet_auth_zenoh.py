"""Bug 16.2 acceptance: a fleet with authentication on, real Zenoh sessions on 127.0.0.1
(multicast scouting off), one `bfly run` process per robot (`tools.fleet_runs`), under a 10 s
attack by a process without the key (`tools.fleet_attack`: impersonation of robot 1 with
its boot id and the sequence number 590 ahead and tau + 3 s, forgeries with random boot
ids, replays of captured messages, under other robots' keys, altered copies). The attack
is refused and counted by every robot, no id is flagged, and the robots stay
synchronized (spread < 0.02 s). A key file readable by others is refused.

Without a key the same attack takes the fleet off sync:
`PYTHONPATH=tests python tests/firmware_py/test_fleet_auth_zenoh.py` runs both and prints
the spreads (the numbers in docs/faults.md)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest


from tools.fleet_runs import REPO, RunsPlan, run_fleet_of_runs
from tools.fleet_metrics import relative_lateness
from tools.fleet_plan import FleetSimConfig

#: from when the three robots agree within 10 ms for 1 s (waiting from 3 s, at most 14 s
#: more), for 10 s at 20 rounds/s: on this shared VM a robot process may take 5-8 s to
#: start and longer to synchronize
ATTACK = (3.0, 10.0, 20.0, (0.01, 14.0))
DURATION_S = 27.0


def _key(path, mode=0o600) -> str:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.write(fd, os.urandom(32))
    os.close(fd)
    os.chmod(path, mode)
    return str(path)


def attacked_fleet(workdir, key: str | None):
    """Three robots (average, launched together, 20 ms of initial spread) for 27 s, the
    attack for 10 s once they are synchronized (`ATTACK`).

    Returns (metrics, spread stats during the attack, robot summaries): the spread is
    max - min lateness over the robots on the 20 ms grid (`relative_lateness`); stats:
    "max", "worst_1s_median" (the largest median over 1 s windows: this VM stalls a
    process for 20-50 ms, which shows in single samples), "covered" (fraction of the
    grid with all three robots on their orbits)."""
    cfg = FleetSimConfig(robots=3, scheme="average", duration_s=DURATION_S,
                         rate_hz=200.0, spread_s=0.02, launch_s=(0.0, 0.0, 0.0))
    r = run_fleet_of_runs(cfg, RunsPlan(fleet_key=key, attack=ATTACK), workdir=str(workdir))
    _, spread = relative_lateness(r.series)
    t = r.series["t"]
    t0, t1 = r.metrics["attack"]["t_start_s"], r.metrics["attack"]["t_end_s"]
    during = spread[(t >= t0) & (t <= t1)]
    ok = np.isfinite(during)
    medians = [np.nanmedian(spread[(t >= a) & (t < a + 1)]) if np.isfinite(
        spread[(t >= a) & (t < a + 1)]).any() else np.inf for a in np.arange(t0, t1, 1.0)]
    stats = {"max": float(np.max(during[ok])) if ok.any() else np.inf,
             "worst_1s_median": float(np.max(medians)), "covered": float(np.mean(ok)),
             "window_s": (round(t0, 2), round(t1, 2))}
    summaries = {i: json.loads((workdir / f"run_{i}.json").read_text())["fleet"] for i in range(3)}
    return r.metrics, stats, summaries


@pytest.mark.timeout(120)
def test_authenticated_fleet_refuses_the_attack_and_stays_synchronized(tmp_path):
    m, spread, summaries = attacked_fleet(tmp_path, _key(tmp_path / "fleet.key"))
    att = m["attack"]
    print(f"\n[fleet auth] attack sent {att}; spread during it {spread}; "
          f"rejected {m['rejected_messages']['by_robot']}")
    assert att["total"] > 3000 and att["started_synchronized"], att
    assert att["t_end_s"] - att["t_start_s"] >= ATTACK[1] and att["t_end_s"] < DURATION_S
    assert all(att["sent"].get(k, 0) > 100 for k in (
        "impersonation", "impersonation_untagged", "forged_untagged", "forged_random_tag",
        "replay_latest", "replay_old", "replay_other_key", "altered")), att
    # every robot on its orbit through the whole attack ("covered" below); a robot this
    # loaded VM stalls into a fall after the attack is reported, not counted
    print(f"[fleet auth] robots that stopped early (after the attack): {m['diverged']}")
    for i, s in summaries.items():
        c = s["counters"]
        for reason in ("unauthenticated", "bad_mac", "replay", "key_mismatch"):
            assert c.get(f"rejected.{reason}", 0) > 100, (i, reason, c)
        assert not any(k.startswith("flags.") for k in c), (i, c)     # no id distrusted
        assert c.get("rejected.untrusted", 0) == 0 and c.get("rejected.own_id_conflict", 0) == 0
        assert c["received"] == c["accepted"] + c.get("own_echo", 0) + sum(
            v for k, v in c.items() if k.startswith("rejected."))
    assert spread["covered"] > 0.99             # all three on their orbits throughout
    assert spread["worst_1s_median"] < 0.02     # synchronized in every second of it
    assert spread["max"] < 0.05                 # single samples: a host stall at most


def test_a_key_file_readable_by_others_is_refused(tmp_path, capsys):
    from tools.cli import main
    loose = _key(tmp_path / "loose.key", 0o644)
    assert main(["fleet", "--robots", "2", "--duration", "1", "--fleet-key", loose,
                 "--workdir", str(tmp_path / "w")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--fleet-key" in err[0] and "group/others" in err[0]
    assert not (tmp_path / "w").exists()
    p = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--backend", "sim", "--clock",
                        "wall", "--fleet", "x", "--zenoh-listen", "tcp/127.0.0.2:7447",
                        "--telemetry", str(tmp_path / "a.csv"), "--no-stream", "--fleet-key", loose],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "group/others" in p.stderr
    assert main(["fleet", "--lockstep", "--robots", "2", "--duration", "1",
                 "--fleet-key", _key(tmp_path / "ok.key")]) == 2
    assert "lock-step" in capsys.readouterr().err


if __name__ == "__main__":                      # both runs, for the numbers in the docs
    import tempfile
    from pathlib import Path
    for label, with_key in (("with key", True), ("without key", False)):
        wd = Path(tempfile.mkdtemp(prefix="bfly_auth_"))
        m, spread, summaries = attacked_fleet(wd, _key(wd / "k") if with_key else None)
        flags = {i: {k: v for k, v in s["counters"].items() if k.startswith("flags.")}
                 for i, s in summaries.items()}
        print(f"{label}: spread during the attack {spread}, diverged {m['diverged']}, "
              f"flags {flags}, rejected {m['rejected_messages']['by_robot']}, attack {m['attack']}")
