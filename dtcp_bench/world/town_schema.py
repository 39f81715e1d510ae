"""The schema of a town file (``routes/towns/*.toml``): pydantic models, unknown keys refused."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from dtcp_bench.types import JunctionKind


class SignalTiming(BaseModel):
    """Phase durations of a signalised junction."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    green: float = Field(default=12.0, gt=0)  # [s] per phase
    yellow: float = Field(default=3.0, gt=0)  # [s]
    all_red: float = Field(default=1.5, ge=0)  # [s] clearance between phases


class JunctionSpec(BaseModel):
    """One junction as written: where it is and what controls it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    id: str = Field(min_length=1)
    kind: JunctionKind
    x: float  # [m]
    y: float  # [m]
    size: float | None = Field(None, gt=0)  # [m] half-size of the junction box; default from the widest arm
    ring_radius: float = Field(14.0, gt=4)  # [m] roundabouts: centre line of the inner ring lane
    ring_lanes: int = Field(1, ge=1, le=3)  # roundabouts
    signal: SignalTiming = Field(default_factory=SignalTiming)  # signalised junctions


class RoadSpec(BaseModel):
    """One two-way road between two junctions, as written."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    from_: str = Field(alias="from", min_length=1)
    to: str = Field(min_length=1)
    lanes: int = Field(1, gt=0, le=4)  # per direction
    speed_limit: float | None = Field(None, gt=0, le=40)  # [m/s]
    sidewalk: bool = True
    crosswalks: bool = True  # at the ends that meet a signalised, stop or uncontrolled junction


class TownSpec(BaseModel):
    """A whole town file."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1)
    description: str = ""
    split: Literal["train", "select", "heldout"]  # select: for checkpoint selection, never trained on
    lane_width: float = Field(3.5, gt=2, le=5)  # [m]
    sidewalk_width: float = Field(2.5, gt=0, le=6)  # [m]
    default_speed_limit: float = Field(11.1, gt=0, le=40)  # [m/s] (40 km/h)
    junctions: list[JunctionSpec] = Field(min_length=2)
    roads: list[RoadSpec] = Field(min_length=1)
