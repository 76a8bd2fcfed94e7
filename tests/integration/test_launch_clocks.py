"""Real mode with disagreeing GPS clocks: uav-sitl with ArduCopter's habits, vehicles' clocks
1.2-3.2 s behind the wall clock and one of them a further second behind the others.

ArduCopter SITL's GPS clock is its start time truncated to the second plus simulated time,
so it lags the wall clock and two vehicles may disagree by a second. The launcher must
convert each agent's event times with that agent's own clock offset: taking GPS time for
the wall clock made a loss detected ~2 s after the cut read as ~0.5 s (an early loss) and
the detection bound checked nothing. Three UAVs, UAV 2 cut at 14 s and restored at 20 s, all
home after 24 s.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow(70)]
BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]
CUT = 14.0
# ArduCopter's habits, readiness shortened; vehicle 3's clock one second behind 1's and 2's
SITL_OPTIONS = "--arducopter-like --ready-after-s 3 --gps-offset=-1.2,-1.2,-2.2"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    data = tomllib.loads((ROOT / "configs" / "ardupilot-3uav.toml").read_text())
    text = (ROOT / "configs" / "ardupilot-3uav.toml").read_text().split("[[events]]")[0]
    text = text.replace(f"duration_s = {data['duration_s']}", "duration_s = 70")
    text += (f'[[events]]\nat_s = {CUT}\naction = "cut"\nuav = 2\n\n[[events]]\nat_s = 20\naction = "restore"\n'
             'uav = 2\n\n[[events]]\nat_s = 24\naction = "end"\n')
    tmp = tmp_path_factory.mktemp("clocks")
    scenario = tmp / "clocks.toml"
    scenario.write_text(text)
    out = tmp / "run"
    r = subprocess.run([str(BIN / "uav-launch"), str(scenario), f"--sitl-options={SITL_OPTIONS}", "--out", str(out),
                        "--no-plots"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out


def test_detection_is_within_delta_plus_t_and_never_early_on_disagreeing_clocks(run_dir: Path) -> None:
    s = json.loads((run_dir / "summary.json").read_text())
    delta, period = s["params"]["lost_after_s"], s["params"]["heartbeat_period_s"]
    (loss,) = s["losses"]
    assert loss["uav"] == 2 and set(loss["detected_at_s"]) == {"1", "3"}
    for obs, t in loss["detected_at_s"].items():
        assert delta - period - 0.1 <= t - CUT <= delta + period, (obs, t - CUT)
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    assert all(e["subject"] == 2 or e["uav"] == 2 for e in events if e["kind"] == "lost")  # no live UAV lost
    assert s["violations"] == []


def test_each_agents_clock_offset_is_its_own(run_dir: Path) -> None:
    offsets = {int(u): off for u, off in json.loads((run_dir / "run.json").read_text())["agent_clock_minus_wall_s"].items()}
    assert set(offsets) == {1, 2, 3}
    assert all(-3.3 < off < -1.1 for off in offsets.values()), offsets  # 1.2 s behind, plus the truncation
    assert abs(offsets[1] - offsets[2]) < 0.1 and abs(offsets[3] - offsets[1] + 1.0) < 0.1, offsets
