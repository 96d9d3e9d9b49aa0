"""A quiet, headless JSBSim flight dynamics model with exactly repeatable resets.

JSBSim's ``reset_to_initial_conditions`` re-runs the initial conditions held in its
``FGInitialCondition`` object. Setting that object through ``ic/*`` properties is not
idempotent: every setter converts through the previous position, speed and wind, so the same
values written before two resets leave round-off differences (about 1e-12) that then grow along
the trajectory. Loading a version-2 initialisation file instead sets position (ECEF), attitude
(local frame) and velocity (local NED frame) directly, which makes every reset from the same
:class:`InitialState` bit-identical, whatever was flown before.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from xml.etree import ElementTree

import jsbsim

from sim.units import FPS_PER_KT

# WGS84 semi-axes in feet, as JSBSim's FGInertial uses them.
_SEMI_MAJOR_FT = 20925646.32546
_SEMI_MINOR_FT = 20855486.5951
_ECCENTRICITY_SQ = 1.0 - (_SEMI_MINOR_FT / _SEMI_MAJOR_FT) ** 2

# Milspec turbulence (JSBSim turb-type 3): wind at 20 ft AGL and the probability-of-exceedance
# index, after MIL-HDBK-1797 (light 15 kt / 1e-2, moderate 30 kt / 1e-3, severe 45 kt / 1e-5).
# Extreme is the milspec's last curve (1e-6), index 7.
_MILSPEC = {"light": (15.0, 3), "moderate": (30.0, 4), "severe": (45.0, 6), "extreme": (45.0, 7)}
_TURB_TYPE_MILSPEC = 3
_VOLUMETRIC_EFFICIENCY = "propulsion/engine/volumetric-efficiency"
# The c172p's fifth point mass (its baggage, empty as loaded) carries any ballast.
_BALLAST_WEIGHT = "inertia/pointmass-weight-lbs[4]"
_BALLAST_X = "inertia/pointmass-location-X-inches[4]"


@contextlib.contextmanager
def _stdout_silenced() -> Iterator[None]:
    """Point file descriptor 1 at /dev/null for the block (C++ code writes there directly)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def geodetic_to_ecef_ft(
    lat_deg: float, lon_deg: float, alt_ft: float
) -> tuple[float, float, float]:
    """WGS84 geodetic latitude, longitude and height to Earth-centred, Earth-fixed feet."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    n = _SEMI_MAJOR_FT / math.sqrt(1.0 - _ECCENTRICITY_SQ * math.sin(lat) ** 2)
    return (
        (n + alt_ft) * math.cos(lat) * math.cos(lon),
        (n + alt_ft) * math.cos(lat) * math.sin(lon),
        (n * (1.0 - _ECCENTRICITY_SQ) + alt_ft) * math.sin(lat),
    )


def isa_density_ratio(altitude_ft: float) -> float:
    """Density ratio sigma of the ISA troposphere at a pressure altitude."""
    return (1.0 - 6.8755856e-6 * altitude_ft) ** 4.2558797


@dataclass(frozen=True)
class InitialState:
    """A fully specified start: position, attitude, velocity, rotation and the wind.

    Without ``ground_velocity_fps`` the air-relative velocity is ``airspeed_kcas`` horizontal
    along the heading (a level flight path); without ``body_rates_dps`` the aircraft starts
    without rotation. Either, given, is the start's own (ground velocity north, east, down in
    ft/s; body rates p, q, r in deg/s), as X-Plane takes its velocity and rate datarefs.
    """

    latitude_deg: float
    longitude_deg: float
    altitude_ft: float
    heading_deg: float
    pitch_deg: float
    roll_deg: float
    airspeed_kcas: float
    wind_speed_kts: float = 0.0
    wind_from_deg: float = 0.0
    ground_velocity_fps: tuple[float, float, float] | None = None
    body_rates_dps: tuple[float, float, float] | None = None
    terrain_elevation_ft: float = 0.0  # MSL, of flat ground under the whole flight

    def to_ic_xml(self) -> str:
        """A JSBSim version-2 initialisation file for this state (it holds the ground velocity:
        the air-relative one plus the wind)."""
        x, y, z = geodetic_to_ecef_ft(self.latitude_deg, self.longitude_deg, self.altitude_ft)
        v_north, v_east, v_down = self.ground_velocity_fps or self._level_ground_velocity_fps()
        rates = ""
        if self.body_rates_dps is not None:
            p, q, r = self.body_rates_dps
            rates = f"""
  <attitude_rate unit="DEG/SEC" frame="BODY">
    <x>{p!r}</x> <y>{q!r}</y> <z>{r!r}</z>
  </attitude_rate>"""
        return f"""<?xml version="1.0"?>
<initialize name="skybridge" version="2.0">
  <position frame="ECEF">
    <x unit="FT">{x!r}</x> <y unit="FT">{y!r}</y> <z unit="FT">{z!r}</z>
  </position>
  <orientation unit="DEG" frame="LOCAL">
    <roll>{self.roll_deg!r}</roll> <pitch>{self.pitch_deg!r}</pitch> <yaw>{self.heading_deg!r}</yaw>
  </orientation>
  <velocity unit="FT/SEC" frame="LOCAL">
    <x>{v_north!r}</x> <y>{v_east!r}</y> <z>{v_down!r}</z>
  </velocity>{rates}
  <elevation unit="FT">{self.terrain_elevation_ft!r}</elevation>
</initialize>
"""

    def _level_ground_velocity_fps(self) -> tuple[float, float, float]:
        tas_fps = self.airspeed_kcas * FPS_PER_KT / math.sqrt(isa_density_ratio(self.altitude_ft))
        psi = math.radians(self.heading_deg)
        wind_north, wind_east = self.wind_north_east_fps()
        return tas_fps * math.cos(psi) + wind_north, tas_fps * math.sin(psi) + wind_east, 0.0

    def wind_north_east_fps(self) -> tuple[float, float]:
        """The wind velocity (ft/s north, east): it blows *from* ``wind_from_deg``."""
        speed = self.wind_speed_kts * FPS_PER_KT
        toward = math.radians(self.wind_from_deg + 180.0)
        return speed * math.cos(toward), speed * math.sin(toward)


def _aircraft_without_outputs(model: str, workdir: str) -> str:
    """An aircraft folder for ``model`` with no ``<output>`` blocks; returns the folder's parent.

    c172x declares a CSV output, and every reset re-opens that still-open file and prints an
    error. Models without outputs load from the wheel's own folder.
    """
    shipped = os.path.join(jsbsim.get_default_root_dir(), "aircraft")
    model_file = os.path.join(shipped, model, f"{model}.xml")
    if not os.path.isfile(model_file):
        return shipped  # load_model reports the unknown model
    with open(model_file) as f:
        if "<output" not in f.read():
            return shipped
    aircraft = os.path.join(workdir, "aircraft")
    shutil.copytree(os.path.join(shipped, model), os.path.join(aircraft, model))
    tree = ElementTree.parse(model_file)
    for output in tree.getroot().findall("output"):
        tree.getroot().remove(output)
    tree.write(os.path.join(aircraft, model, f"{model}.xml"))
    return aircraft


class FlightDynamics:
    """One JSBSim model, silent and without file output, reset by :meth:`reset`.

    ``fdm[name]`` reads and writes JSBSim properties, as on ``jsbsim.FGFDMExec``.
    """

    def __init__(self, model: str = "c172p", sim_hz: float = 120.0) -> None:
        jsbsim.FGJSBBase().debug_lvl = 0  # before construction: silences the start-up banner
        self.fdm = jsbsim.FGFDMExec(jsbsim.get_default_root_dir())
        self.fdm.set_debug_level(0)
        self._workdir = tempfile.mkdtemp(prefix="skybridge-jsbsim-")
        self.fdm.set_aircraft_path(_aircraft_without_outputs(model, self._workdir))
        if not self.fdm.load_model(model):
            shutil.rmtree(self._workdir, ignore_errors=True)
            raise ValueError(f"JSBSim could not load aircraft model {model!r}")
        self.fdm.disable_output()
        self.fdm.set_dt(1.0 / sim_hz)
        self._ic_path = os.path.join(self._workdir, "reset.xml")
        self.model = model
        self._volumetric_efficiency = self.fdm[_VOLUMETRIC_EFFICIENCY]
        self._ballast_x_in = self.fdm[_BALLAST_X]
        self.fdm.run_ic()  # the mass properties are computed from here on
        self.loaded_weight_lbs = self.fdm["inertia/weight-lbs"]
        self.loaded_cg_x_in = self.fdm["inertia/cg-x-in"]

    def node(self, name: str) -> jsbsim.FGPropertyNode:
        """The property node for ``name``: its bound getters and setters skip the name lookup
        (a ``set_double_value`` costs about 50 ns, ``fdm[name] = v`` several hundred)."""
        node = self.fdm.get_property_manager().get_node(name)
        if node is None:
            raise KeyError(f"{self.model} has no property {name!r}")
        return node

    def __getitem__(self, name: str) -> float:
        return self.fdm[name]

    def __setitem__(self, name: str, value: float) -> None:
        self.fdm[name] = value

    def set_airframe(
        self,
        power_fraction: float = 1.0,
        ballast_lbs: float = 0.0,
        ballast_x_in: float | None = None,
    ) -> None:
        """Scale the engine's power and load ballast (at ``ballast_x_in``, inches aft of the
        datum; by default where the model's baggage sits) from the next :meth:`reset` on; the
        defaults restore the model as loaded.

        With a fixed-pitch propeller the absorbed power grows with rpm cubed and the engine's
        with torque (proportional to its volumetric efficiency) times rpm, so full-throttle
        power scales with the efficiency to the 3/2: the efficiency is scaled by
        ``power_fraction ** (2/3)``.
        """
        self.fdm[_VOLUMETRIC_EFFICIENCY] = self._volumetric_efficiency * power_fraction ** (2 / 3)
        self.fdm[_BALLAST_WEIGHT] = ballast_lbs
        self.fdm[_BALLAST_X] = self._ballast_x_in if ballast_x_in is None else ballast_x_in

    def reset(
        self,
        state: InitialState,
        *,
        random_seed: int,
        turbulence: str = "none",
        sea_level_altitude: bool = False,
    ) -> None:
        """Put the aircraft at ``state`` with engines running and the given weather.

        ``state.altitude_ft`` is the WGS84 height of the ECEF position the file holds, which
        JSBSim reports as a sea-level altitude (``position/h-sl-ft``) 5 ppm higher (at 37 deg:
        2500 m reads 2500.013 m). With ``sea_level_altitude`` it is that reported altitude,
        exactly: what a placement (:meth:`sim.c172.C172Env.set_pose`) reads back. Episode
        starts keep the file's height, the bits every training run was made with.
        """
        with open(self._ic_path, "w") as f:
            f.write(state.to_ic_xml())
        self.fdm.load_ic(self._ic_path, False)
        if sea_level_altitude:  # after the file: it converts through the position just set
            self.fdm["ic/h-sl-ft"] = state.altitude_ft
        # Wind belongs to the initial conditions: a trim re-runs them and would drop it otherwise.
        # These setters keep the ground velocity; JSBSim's direction is where the wind blows to.
        self.fdm["ic/vw-mag-fps"] = state.wind_speed_kts * FPS_PER_KT
        self.fdm["ic/vw-dir-deg"] = (state.wind_from_deg + 180.0) % 360.0
        self.fdm.reset_to_initial_conditions(0)
        # Seeding after the reset restarts the turbulence generator.
        self.fdm["simulation/randomseed"] = random_seed
        self.fdm["atmosphere/randomseed"] = random_seed
        if turbulence == "none":
            self.fdm["atmosphere/turb-type"] = 0
        else:
            wind_20ft_kts, severity = _MILSPEC[turbulence]
            self.fdm["atmosphere/turb-type"] = _TURB_TYPE_MILSPEC
            self.fdm["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] = (
                wind_20ft_kts * FPS_PER_KT
            )
            self.fdm["atmosphere/turbulence/milspec/severity"] = severity
        self.fdm["propulsion/set-running"] = -1
        self.fdm["fcs/mixture-cmd-norm"] = 1.0

    def trim(self) -> bool:
        """JSBSim's full trim; moves the stick positions onto the trim tabs. False if it fails."""
        try:
            with _stdout_silenced():  # JSBSim prints its trim diagnostics on stdout
                self.fdm["simulation/do_simple_trim"] = 1
        except jsbsim.TrimFailureError:
            return False
        for stick, tab in (
            ("fcs/aileron-cmd-norm", "fcs/roll-trim-cmd-norm"),
            ("fcs/elevator-cmd-norm", "fcs/pitch-trim-cmd-norm"),
            ("fcs/rudder-cmd-norm", "fcs/yaw-trim-cmd-norm"),
        ):
            self.fdm[tab] = self.fdm[tab] + self.fdm[stick]
            self.fdm[stick] = 0.0
        return True

    def run(self, steps: int) -> None:
        """Advance ``steps`` integration steps."""
        run = self.fdm.run
        for _ in range(steps):
            run()

    def close(self) -> None:
        shutil.rmtree(self._workdir, ignore_errors=True)
