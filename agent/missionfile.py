"""Reading mission/scenario TOML files: the file side of ``agent.protocol.mission``."""
from __future__ import annotations

import tomllib
from pathlib import Path

from agent.protocol.config import ProtocolConfig
from agent.protocol.mission import Mission, MissionFile, MissionFileError, parse_mission


def read_mission_file(path: str | Path) -> MissionFile:
    """Load and validate a mission/scenario TOML file."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MissionFileError(f"{p}: file not found") from None
    except tomllib.TOMLDecodeError as err:
        raise MissionFileError(f"{p}: not valid TOML: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise MissionFileError(f"{p}: cannot read: {err}") from None
    if "plan" in raw:  # targets planned in QGroundControl (agent/planfile.py)
        from agent.planfile import merge_plan

        raw = merge_plan(raw, p.parent, str(p))
    return parse_mission(raw, str(p))


def load_mission(path: str | Path, uav_id: int | None = None) -> tuple[Mission, ProtocolConfig, MissionFile]:
    """Mission, protocol config and raw file for an agent; ``uav_id`` must be in the file if given."""
    mf = read_mission_file(path)
    if uav_id is not None and uav_id not in {u.id for u in mf.uavs}:
        raise MissionFileError(f"{path}: field 'uavs': no entry with id {uav_id}")
    return Mission.from_file(mf), mf.protocol, mf
