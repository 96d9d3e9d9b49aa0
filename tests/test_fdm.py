import pytest

from sim.fdm import FlightDynamics, InitialState


@pytest.fixture
def flight():
    fdm = FlightDynamics("c172p")
    yield fdm
    fdm.close()


def test_reset_puts_the_aircraft_where_asked(flight):
    state = InitialState(
        latitude_deg=-33.9,
        longitude_deg=151.2,
        altitude_ft=4500.0,
        heading_deg=75.0,
        pitch_deg=3.0,
        roll_deg=-10.0,
        airspeed_kcas=90.0,
        wind_speed_kts=12.0,
        wind_from_deg=180.0,
    )
    flight.reset(state, random_seed=1)
    assert flight["position/lat-geod-deg"] == pytest.approx(-33.9, abs=1e-9)
    assert flight["position/long-gc-deg"] == pytest.approx(151.2, abs=1e-9)
    assert flight["position/h-sl-ft"] == pytest.approx(4500.0, abs=0.1)
    assert flight["attitude/psi-deg"] == pytest.approx(75.0, abs=1e-9)
    assert flight["attitude/theta-deg"] == pytest.approx(3.0, abs=1e-9)
    assert flight["attitude/phi-deg"] == pytest.approx(-10.0, abs=1e-9)
    assert flight["velocities/vc-kts"] == pytest.approx(90.0, abs=0.5)
    assert flight["atmosphere/wind-north-fps"] == pytest.approx(
        12.0 * 1.68781, rel=1e-4
    )  # from the south
    assert flight["velocities/h-dot-fps"] == pytest.approx(0.0, abs=1e-6)


def test_unknown_property_and_model_raise(flight):
    with pytest.raises(KeyError, match="no property"):
        flight.node("fcs/warp-drive-cmd-norm")
    with pytest.raises(ValueError, match="c999"):
        FlightDynamics("c999")


def test_c172x_resets_without_output_errors(capfd):
    fdm = FlightDynamics("c172x")
    state = InitialState(47.0, -122.0, 4000.0, 200.0, 2.0, 0.0, 100.0)
    for _ in range(3):
        fdm.reset(state, random_seed=0)
        fdm.run(12)
    assert fdm.node("ap/heading_hold").get_name() == "heading_hold"  # JSBSim's autopilot is there
    fdm.close()
    out, err = capfd.readouterr()
    assert "ERROR" not in out + err
