"""Which length unit a Motive export's numbers are in: the file's own Length Units row, a user's
--units or session.json mocap.units, or, when none says, the one unit that makes the base-tip
distance look like a finger. Wrong units make every label wrong by 10x or 1000x, so a guess is
only taken when exactly one unit fits, and the evidence is returned for meta/info.json.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# Short names (what --units and session.json take) -> the Length Units value Motive writes.
UNIT_NAMES = {"mm": "Millimeters", "cm": "Centimeters", "m": "Meters"}
TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
# Base-tip distance of a finger, mm. Below 20 mm nothing holds a camera and an HSA tube pair
# (the seed's tubes are 101.6 mm long); above 400 mm it is an arm, not a finger. The range is
# 20x wide, so a distance of 20-40 file units fits both mm and cm and is refused as ambiguous.
FINGER_MM = (20.0, 400.0)
UNITS_HINT = "give --units mm|cm|m, or set mocap.units in session.json"


def short_name(length_units: str | None) -> str | None:
    """'Millimeters' -> 'mm' (None stays None); the reader has already refused unknown names."""
    if length_units is None:
        return None
    for short, long in UNIT_NAMES.items():
        if long.lower() == length_units.strip().lower():
            return short
    raise ValueError(f"not a Motive length unit: {length_units!r}")


@dataclass
class UnitChoice:
    units: str  # "mm" | "cm" | "m"
    source: str  # "flag" | "session.json" | "file" | "inferred"
    reason: dict = field(default_factory=dict)  # what the choice rests on, for meta/info.json

    @property
    def to_mm(self) -> float:
        return TO_MM[self.units]


def plausible_units(distance_file_units: float) -> list[str]:
    """The units in which a base-tip distance given in the file's numbers is finger-sized."""
    lo, hi = FINGER_MM
    return [u for u, k in TO_MM.items() if lo <= distance_file_units * k <= hi]


def choose_units(file_units: str | None, flag: str | None, session_units: str | None) -> UnitChoice | None:
    """The unit stated by --units, session.json or the file (in that order of precedence); None
    when nobody states one. Raises ValueError (message without the file) when an explicit unit
    contradicts the file's own Length Units row."""
    for given, source in ((flag, "flag"), (session_units, "session.json")):
        if given is None:
            continue
        if file_units is not None and given != file_units:
            where = "--units" if source == "flag" else "mocap.units in session.json"
            raise ValueError(f"{where} says {given!r} but the export's Length Units row says "
                             f"{UNIT_NAMES[file_units]!r}; drop the override or fix the file")
        return UnitChoice(given, source, {"file_length_units": None if file_units is None else UNIT_NAMES[file_units]})
    if file_units is not None:
        return UnitChoice(file_units, "file", {"file_length_units": UNIT_NAMES[file_units]})
    return None


def infer_units(distance_file_units: float) -> UnitChoice:
    """The unit from the median base-tip distance (file's numbers); ValueError when not exactly
    one unit makes it finger-sized. The message lists the distance in each unit."""
    fits = plausible_units(distance_file_units)
    as_mm = {u: distance_file_units * k for u, k in TO_MM.items()}
    lo, hi = FINGER_MM
    if len(fits) != 1:
        spelled = ", ".join(f"{as_mm[u]:.4g} mm if {u}" for u in TO_MM)
        verdict = "no unit makes" if not fits else f"both {' and '.join(fits)} make"
        raise ValueError(f"no Length Units row, so the units are unknown, and {verdict} the median "
                         f"base-tip distance ({distance_file_units:.4g} in the file's numbers: {spelled}) "
                         f"a finger's {lo:.0f}-{hi:.0f} mm; {UNITS_HINT}")
    return UnitChoice(fits[0], "inferred", {
        "file_length_units": None,
        "why": f"no Length Units row; only {fits[0]} puts the median base-tip distance in {lo:.0f}-{hi:.0f} mm",
        "base_tip_median_file_units": distance_file_units,
        "base_tip_median_mm_if": as_mm,
        "finger_range_mm": [lo, hi],
    })
