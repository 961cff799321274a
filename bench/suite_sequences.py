"""The sequences of `bench/suite`: one row each, with a stable short name and a class.

No dependencies (standard library only). A row says how its sequence is made:

- `synth`: `scout synth --preset PRESET --frames N [--width W --height H]` (the generator's own
  size, 320x240, is asked for without --width/--height so that an older binary still makes it);
- `semireal`: `bench/semireal.py --frames A:B --movers M --scenario S --size WxH --seed 1`
  (real 7-Scenes frames, 300-999 only, with composited movers; `--movers 0` = real static);
- `tum`: an existing TUM-layout folder (the fixture `tests/data/tum_fr1_desk_9`).

Frame counts are set so that the default suite fits in about an hour on a 2-core machine (see
COST_S_PER_FRAME and bench/README.md); rows below 300 frames say so in the table's notes.
"""

from __future__ import annotations

from dataclasses import dataclass

CLASSES = ("synthetic-dynamic", "synthetic-static", "semi-real-dynamic", "real-static")
DYNAMIC_CLASSES = ("synthetic-dynamic", "semi-real-dynamic")

# Existing dynamic presets and the ones being added (a binary that lacks one marks its row
# "missing preset").
DYNAMIC_PRESETS = ["dynamic_walk", "dynamic_crowd", "dynamic_static_cam", "dynamic_rpy"]
NEW_PRESETS = [
    "noise_texture_walk",  # fine-grained noise textures, people
    "flat_texture_halfsphere",  # large flat textures, people
    "big_movers",  # people covering up to 45 % that stop, turn and walk toward the camera
    "halfsphere_fast",  # TUM-speed halfsphere path with people
    "rpy_fast",  # TUM-speed roll-pitch-yaw path with people
    "exposure_walk",  # exposure changes
    "blur_walk",  # motion blur
    "depth_holes_walk",  # depth holes on dark and glossy surfaces
]
STATIC_CONTROL = ["static_xyz"]  # one static synthetic row as a control

GENERATOR_SIZE = (320, 240)  # `scout synth`'s size when no --width/--height is given


@dataclass
class Row:
    name: str
    cls: str
    kind: str  # synth | semireal | tum
    width: int
    height: int
    frames: int  # frames asked for (a tum row: the folder's own)
    preset: str = ""
    real_range: tuple[int, int] = (0, 0)  # semireal: first real frame, end (exclusive)
    movers: int = 0
    scenario: str = "walk"
    path: str = ""  # tum: folder relative to the repository root
    open3d_by_default: bool = False
    quick: bool = False

    def frame_note(self, cap: int | None) -> str | None:
        """Why the row has fewer than 300 frames, for the table's notes."""
        if self.kind == "tum":
            return None
        if cap and cap < self.frames:
            return f"{cap} frames (--frames cap)"
        if self.quick:
            return f"{self.frames} frames (--quick)"
        return f"{self.frames} frames (time budget)" if self.frames < 300 else None

    @property
    def size(self) -> str:
        return f"{self.width}x{self.height}"

    def describe(self) -> str:
        if self.kind == "synth":
            return f"scout synth --preset {self.preset}"
        if self.kind == "semireal":
            a, b = self.real_range
            return f"semireal.py --frames {a}:{b} --movers {self.movers} --scenario {self.scenario}"
        return self.path


def synth_row(preset: str, width: int, height: int, frames: int) -> Row:
    cls = "synthetic-static" if preset.startswith("static_") else "synthetic-dynamic"
    return Row(f"syn-{preset}-{width}", cls, "synth", width, height, frames, preset=preset)


def semireal_row(tag: str, first: int, frames: int, movers: int, scenario: str, width: int, height: int) -> Row:
    cls = "semi-real-dynamic" if movers > 0 else "real-static"
    prefix = "semi" if movers > 0 else "real-7s"
    name = f"{prefix}-{tag}-{first}-{width}" if tag else f"{prefix}-{first}-{width}"
    return Row(name, cls, "semireal", width, height, frames, real_range=(first, first + frames), movers=movers,
               scenario=scenario, open3d_by_default=True)


def default_rows() -> list[Row]:
    """The full suite: 29 rows, estimated at under an hour on 2 cores with the default configurations.

    semi-walk2 runs all 300 frames: its second half (a walker covering a third of the view) is
    where the trackers once followed the mover (BENCHMARKS.md, sessions 8 and 9)."""
    rows = [synth_row(p, 320, 240, 200) for p in DYNAMIC_PRESETS + NEW_PRESETS + STATIC_CONTROL]
    rows += [synth_row(p, 640, 480, 120) for p in ["dynamic_walk", "dynamic_crowd"] + NEW_PRESETS]
    rows += [
        semireal_row("walk2", 300, 300, 2, "walk", 640, 480),
        semireal_row("mix3", 600, 150, 3, "mix", 640, 480),
        semireal_row("mix3", 700, 200, 3, "mix", 320, 240),
        semireal_row("toward2", 400, 200, 2, "toward", 320, 240),
        semireal_row("", 300, 150, 0, "walk", 640, 480),
        Row("real-tum-fr1desk9", "real-static", "tum", 640, 480, 9, path="tests/data/tum_fr1_desk_9",
            open3d_by_default=True),
    ]
    return rows


def quick_rows() -> list[Row]:
    """Six rows of 100 frames: a smoke test of every kind of sequence (a few minutes)."""
    rows = [
        synth_row("dynamic_walk", 320, 240, 100),
        synth_row("big_movers", 320, 240, 100),
        synth_row("halfsphere_fast", 320, 240, 100),
        semireal_row("mix3", 600, 100, 3, "mix", 320, 240),
        semireal_row("", 300, 100, 0, "walk", 640, 480),
        Row("real-tum-fr1desk9", "real-static", "tum", 640, 480, 9, path="tests/data/tum_fr1_desk_9",
            open3d_by_default=True),
    ]
    for row in rows:
        row.quick = True
    return rows


# Rough cost in seconds per frame on the 2-core machine (measured for semireal.py and Open3D with
# a concurrent build running; Scout's from BENCHMARKS.md's ms/frame plus start-up): used only to
# print an estimate before a run. Keys: config -> (320x240, 640x480).
COST_S_PER_FRAME = {
    "default": (0.15, 0.25),
    "uniform": (0.15, 0.25),
    "fast": (0.03, 0.06),
    "open3d": (0.33, 1.35),
    "generate-synth": (0.03, 0.08),
    "generate-semireal": (0.15, 0.32),
}


def estimate_s(row: Row, configs: list[str]) -> float:
    big = 1 if row.width * row.height > 320 * 240 else 0
    total = 0.0
    for config in configs:
        total += COST_S_PER_FRAME[config][big] * row.frames + 1.0
    if row.kind != "tum":
        total += COST_S_PER_FRAME[f"generate-{row.kind}"][big] * row.frames
    return total
