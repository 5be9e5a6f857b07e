"""Which device a session runs on, by the URL of ``--rig``.

=============================  ================================================================
``udp://127.0.0.1:PORT``       the project's rig (``rehab-ilc rig serve``), over its
                               authenticated UDP link (:class:`~rehab_ilc.realtime.device.UdpDevice`)
``daq://127.0.0.1:PORT``       an NI-DAQmx card through an NI gRPC device server on this machine:
                               NI's, or the DAQ twin of ``rehab-ilc rig serve --as daq``
                               (:class:`~rehab_ilc.realtime.daq.NidaqmxDevice`)
``daq://local``                an NI-DAQmx card on this machine's NI-DAQmx driver
``canopen://INTERFACE/CHAN``   CiA 402 drives on a CAN bus through python-can's INTERFACE
                               (``socketcan``, ``pcan``, ...) and CHAN (``can0``);
                               ``canopen://virtual/NAME`` starts the CANopen twin's drives on
                               python-can's virtual bus in this process
                               (:class:`~rehab_ilc.realtime.canopen.CanopenDevice`)
=============================  ================================================================

The session, its supervisor, its recording and its learning are the same on every backend;
only the device differs.
"""

from __future__ import annotations

from dataclasses import dataclass

from .device import Device, DeviceError, loopback_port, parse_rig_url

SCHEMES = ("udp", "daq", "canopen")


@dataclass(frozen=True)
class RigUrl:
    """A parsed ``--rig`` URL.

    Attributes
    ----------
    scheme : str
        One of :data:`SCHEMES`.
    address : str or None
        ``HOST:PORT`` of the rig or the device server, ``INTERFACE/CHANNEL`` of a CAN bus; None
        for ``daq://local``.
    url : str
        The URL as given.
    """

    scheme: str
    address: str | None
    url: str


def parse_url(url: str) -> RigUrl:
    """``--rig``'s URL, checked: its backend and where it is.

    Parameters
    ----------
    url : str
        ``udp://127.0.0.1:PORT``, ``daq://127.0.0.1:PORT``, ``daq://local`` or
        ``canopen://INTERFACE/CHANNEL``.

    Returns
    -------
    RigUrl
        The scheme and the address.

    Raises
    ------
    ValueError
        In one line naming ``--rig``: an unknown scheme, a host other than this machine's
        loopback, or a port that is not an integer in its range.
    """
    scheme, sep, rest = url.partition("://")
    if not sep or scheme not in SCHEMES:
        raise ValueError(
            "--rig: expected udp://127.0.0.1:PORT, daq://127.0.0.1:PORT, daq://local or "
            f"canopen://INTERFACE/CHANNEL, got {url!r}"
        )
    if scheme == "udp":
        udp_host, udp_port = parse_rig_url(url)
        return RigUrl("udp", f"{udp_host}:{udp_port}", url)
    if scheme == "canopen":
        interface, _, channel = rest.partition("/")
        if not interface or not channel or "/" in channel:
            raise ValueError(
                f"--rig: expected canopen://INTERFACE/CHANNEL (e.g. canopen://socketcan/can0), got {url!r}"
            )
        return RigUrl("canopen", f"{interface}/{channel}", url)
    if rest == "local":
        return RigUrl("daq", None, url)
    # NI's device server answers anyone who reaches it unless it is set up with TLS, which
    # this backend does not do: one on this machine only
    p = loopback_port(rest, "a DAQ device server on")
    return RigUrl("daq", f"127.0.0.1:{p}", url)


def open_device(url: str, cfg, key_file=None, limits=None) -> Device:
    """The device ``url`` names, for a session of ``cfg`` (not yet opened).

    Parameters
    ----------
    url : str
        ``--rig``'s URL (:func:`parse_url`).
    cfg : Config
        The session's configuration; without the backend's ``[device.daq]`` or
        ``[device.canopen]`` section, the section's defaults (docs/daq.md, docs/canopen.md).
    key_file : path-like, optional
        The UDP rig's key file (:class:`~rehab_ilc.realtime.device.UdpDevice`); not used by
        the other backends.
    limits : object, optional
        A ``[safety]`` section the UDP rig is asked to hold as well (default ``cfg.safety``);
        on a DAQ card the loop's supervisor holds them alone (a card has no limits of its own:
        its watchdog is its protection).

    Returns
    -------
    Device
        The backend's device.

    Raises
    ------
    ValueError
        ``url`` is not one :func:`parse_url` accepts.
    DeviceError
        The backend cannot drive this configuration (its section's wiring cannot hold the
        session's limits, the wrong actuator), or its library is not installed.
    KeyFileError
        The UDP rig's key file cannot be used.
    """
    parsed = parse_url(url)
    if parsed.scheme == "udp":
        from .device import UdpDevice

        return UdpDevice(url, cfg, key_file=key_file, limits=limits)
    from ..io.config import ConfigError, with_device

    try:  # a configuration without the device's section runs on its default wiring
        cfg = with_device(cfg, parsed.scheme)
    except ConfigError as err:
        raise DeviceError(str(err)) from None
    if parsed.scheme == "canopen":
        from .canopen import CanopenDevice, _canopen

        _canopen()
        assert parsed.address is not None
        interface, channel = parsed.address.split("/")
        if interface != "virtual":
            return CanopenDevice(cfg, interface, channel)
        from .canopen_twin import DriveTwin

        # the virtual bus is this process's: the twin's drives run here, stopped with the device
        twin = DriveTwin(cfg, channel)
        return CanopenDevice(cfg, interface, channel, on_close=twin.close)
    from .daq import NidaqmxDevice, _nidaqmx

    _nidaqmx()  # the daq extra, before anything else is set up
    return NidaqmxDevice(cfg, address=parsed.address)
