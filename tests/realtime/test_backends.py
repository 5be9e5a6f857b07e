"""``--rig`` URLs: each scheme to its backend, and every wrong one refused in one line naming
``--rig`` before anything is opened."""

import pytest

from rehab_ilc.io.config import load_config
from rehab_ilc.realtime.backends import RigUrl, open_device, parse_url


@pytest.mark.parametrize(
    ("url", "parsed"),
    [
        ("udp://127.0.0.1:47800", RigUrl("udp", "127.0.0.1:47800", "udp://127.0.0.1:47800")),
        ("udp://localhost:9", RigUrl("udp", "127.0.0.1:9", "udp://localhost:9")),
        ("daq://127.0.0.1:31763", RigUrl("daq", "127.0.0.1:31763", "daq://127.0.0.1:31763")),
        ("daq://local", RigUrl("daq", None, "daq://local")),
        ("canopen://socketcan/can0", RigUrl("canopen", "socketcan/can0", "canopen://socketcan/can0")),
    ],
)
def test_each_scheme_names_its_backend_and_address(url, parsed):
    assert parse_url(url) == parsed


@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("127.0.0.1:47800", "expected udp://127.0.0.1:PORT, daq://127.0.0.1:PORT, daq://local or canopen://"),
        ("canopen://socketcan", "expected canopen://INTERFACE/CHANNEL"),
        ("tcp://127.0.0.1:1", "expected udp://"),
        ("daq://10.0.0.5:31763", "a DAQ device server on 127.0.0.1 only"),
        ("daq://127.0.0.1:port", "port must be an integer"),
        ("daq://127.0.0.1:70000", "port must be in 1..65535"),
        ("udp://192.168.1.2:47800", "the rig serves 127.0.0.1 only"),
        ("udp://127.0.0.1:65535", "a session uses PORT + 1"),
    ],
)
def test_a_wrong_url_is_one_line_naming_rig(url, words):
    with pytest.raises(ValueError) as err:
        parse_url(url)
    msg = str(err.value)
    assert msg.startswith("--rig: ") and words in msg and "\n" not in msg


def test_a_daq_url_opens_nothing_until_asked_and_checks_the_wiring_first():
    pytest.importorskip("nidaqmx")
    from rehab_ilc.realtime.daq import NidaqmxDevice
    from rehab_ilc.realtime.device import DeviceError, UdpDevice

    dev = open_device("daq://127.0.0.1:9", load_config(preset="impedance-pam"))
    assert isinstance(dev, NidaqmxDevice) and not dev.opened and dev.address == "127.0.0.1:9"
    assert dev.describe()["server"] == "127.0.0.1:9"
    assert open_device("daq://local", load_config(preset="impedance-pam")).address is None
    # no [device.daq]: the default wiring, checked against the session's limits before anything opens
    with pytest.raises(DeviceError, match=r"device\.daq\.force\.range: a force of \+1000 N"):
        open_device("daq://local", load_config(preset="impedance-pam", overrides=["safety.max_contact_force=1000"]))
    with pytest.raises(DeviceError, match="actuator.kind"):
        open_device("daq://local", load_config(preset="impedance"))  # the card drives valves
    assert isinstance(open_device("udp://127.0.0.1:9", load_config(preset="impedance")), UdpDevice)
