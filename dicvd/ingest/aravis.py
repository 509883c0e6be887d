"""Live acquisition from GenICam cameras (GigE Vision, USB3 Vision) through Aravis into zarr.

One camera or a stereo pair on a shared trigger stream into ``frames.zarr`` through
:class:`storage.frames.FrameWriter`, without losing frames to the disk:

* a pool of ``n_buffers`` Aravis buffers is pushed to each stream; a *grabber* thread per camera
  pops a filled buffer, copies its image out, pushes the buffer straight back and queues the copy
  (Aravis' pop releases the GIL, so grabbers, writers and the stream threads run concurrently);
* a *writer* thread per camera takes frames off its queue and appends them to the writer, which
  writes whole zarr chunks (DESIGN.md: one frame per write is 20x slower). The grabber never waits
  on the disk: if the writer falls ``max_queue_mb`` behind, frames are dropped *and reported*
  (``n_queue_overruns``) rather than stalling the stream into buffer underruns;
* the main thread only watches the stop conditions (``n_frames``, ``seconds``, ``stop_event``,
  Ctrl-C), reports progress and shuts down cleanly: it stops the grabbers, stops acquisition,
  drains the frames Aravis still holds, and closes the writers, so every frame received so far
  is stored.

Dropped and incomplete frames are never silent. Frame ids (16-bit GigE Vision block ids
``1..65535`` are unwrapped into a monotonic counter, stored as ``frame_id``) are put back in
order (buffers with missing packets can complete late), and every gap in the id sequence is a
dropped frame: listed in the summary and, with ``fill_dropped`` (default), stored as a black
placeholder frame of status ``missing`` so that frame *index* = trigger count, which the DAQ
matching relies on. Frames whose buffer status is not success (missing packets, timeout, size
mismatch, aborted) are stored with their partial data, flagged in ``status``
(:data:`storage.frames.FRAME_STATUS`) and listed as incomplete. Stream statistics
(``stream.get_statistics()`` and all ``get_info_*`` counters: underruns, missing packets,
resends...) are in the summary.

Aravis is imported lazily (PyGObject, ``gi.require_version('Aravis', '0.8')``). Device ids are
the Aravis ids ``dicvd acquire --list`` prints (``Aravis-Fake-GV01``, ``Basler-...``), a MAC
address, an IP address, or ``Fake_1`` for Aravis' built-in fake camera (its interface is enabled
on demand). A GigE Vision camera is not opened through ``Arv.Camera.new(id)``: Aravis sends its
discovery broadcast from every host interface and keeps the interface whichever answer it took
came in on, and a camera may answer through an interface it cannot stream to (the fake camera
bound to 127.0.0.1 answers the 127.0.0.1 *and* the eth0 broadcast; opened through eth0 it sends
its stream to eth0's address over loopback, where Aravis' packet socket on eth0 never sees it:
no frame, no error). dicvd finds the camera's address by discovery and opens it through the
host interface the kernel routes that address through (:func:`open_camera`), the one its
packets come back on. Every acquisition has a start-up timeout (``startup_timeout_s``): a camera
that sends no frame ends the acquisition with a message naming it and what was tried.

Ctrl-C (SIGINT) never raises inside an acquisition: :func:`ctrl_c_stops` turns it into a stop
request, so start-up, streaming, the final flush and the publish all run to a clean end.

Examples
--------
>>> summary = acquire("Fake_1", "frames.zarr", n_frames=500,
...                   config=CameraConfig(width_px=640, height_px=480, frame_rate_hz=500))  # doctest: +SKIP
>>> summary.frames_stored, summary.cameras["left"].dropped_frame_ids                     # doctest: +SKIP
(500, ())
"""
from __future__ import annotations

import contextlib
import heapq
import ipaddress
import queue
import signal
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from dicvd.errors import DicvdError
from storage.frames import FRAME_STATUS, FrameStoreConfig, FrameWriter

PIXEL_FORMATS = {"Mono8": np.uint8, "Mono16": np.uint16}
TRIGGER_MODES = ("free", "software", "hardware")
STATUS_CODE = {v: k for k, v in FRAME_STATUS.items()}
# placeholder gaps larger than this are reported but not filled (a camera reset or a wrong unwrap
# must not write millions of black frames)
MAX_FILL_GAP = 100_000
GVCP_PORT = 3956
# shutdown waits for a thread as long as it makes progress, and gives up (reporting it) after
# this long without any: a writer flushing a 1 GB backlog to a slow disk is not a hang
STALL_S = 60.0


def _aravis():
    try:
        import gi
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as e:
        raise DicvdError(f"Aravis is not available ({e}); install gir1.2-aravis-0.8 and PyGObject "
                         "(pip install 'dicvd[camera]')") from None
    return Aravis


@dataclass(frozen=True)
class CameraConfig:
    """Camera and stream settings, applied to every camera of an acquisition.

    width_px, height_px, offset_x_px, offset_y_px : region of interest (None keeps the device's).
    pixel_format : ``Mono8`` (stored uint8) or ``Mono16`` (stored uint16).
    exposure_us, gain_db : None keeps the device's.
    frame_rate_hz : free-run frame rate; in ``software`` trigger mode the rate of the software
        trigger (default 100 Hz).
    trigger : ``free`` (free run), ``software`` (dicvd fires TriggerSoftware on all cameras at
        once: a shared trigger for a stereo pair), ``hardware`` (an external line, e.g. the DAQ's
        trigger output, on ``trigger_source`` with ``trigger_activation``).
    n_buffers : Aravis buffers per stream (also the reorder window for late frames). None: enough
        for 0.25 s at ``frame_rate_hz`` (at least 64), at most 256 MB of buffers, so that a host
        stall of a quarter second (a busy shared machine) costs no frame.
    packet_size : GigE packet size in bytes; None negotiates the largest the path allows.
    packet_resend : GigE packet resend requests (off to see raw loss).
    packet_delay_ns : GigE inter-packet delay (GevSCPD), None keeps the device's.
    socket_buffer_bytes : GigE receive socket buffer (default 8 MiB, capped by the kernel's
        net.core.rmem_max): packets wait here while the host is busy instead of being lost;
        None lets Aravis size it to one frame.
    max_queue_mb : how far the writer may fall behind before frames are dropped (and reported).
    frame_retention_ms : GigE: how long an incomplete frame waits for missing packets (Aravis
        default 100 ms); None keeps Aravis' default.
    fill_dropped : store dropped frames as black placeholders with status ``missing``.
    startup_timeout_s : every camera must deliver its first frame (complete or not) within this
        long of the start of acquisition, else the acquisition stops with a message naming the
        camera and what was tried. With ``trigger='hardware'`` the first pulse must come within
        it: give a longer one to arm the camera well before the run. None waits for ever.
    """

    width_px: int | None = None
    height_px: int | None = None
    offset_x_px: int = 0
    offset_y_px: int = 0
    pixel_format: str = "Mono8"
    exposure_us: float | None = None
    gain_db: float | None = None
    frame_rate_hz: float | None = None
    trigger: str = "free"
    trigger_source: str = "Line0"
    trigger_activation: str = "RisingEdge"
    n_buffers: int | None = None
    packet_size: int | None = None
    packet_resend: bool = True
    packet_delay_ns: int | None = None
    socket_buffer_bytes: int | None = 8 << 20
    max_queue_mb: float = 1024.0
    frame_retention_ms: float | None = None
    fill_dropped: bool = True
    startup_timeout_s: float | None = 10.0


@dataclass(frozen=True)
class CameraInfo:
    """A discovered camera."""

    device_id: str
    vendor: str
    model: str
    serial: str
    address: str
    protocol: str
    physical_id: str = ""


@dataclass(frozen=True)
class CameraSummary:
    """What one camera delivered.

    frames_received : buffers popped from the stream (complete or not).
    frames_stored : real frames written (complete + incomplete); ``n_placeholders`` more black
        frames stand in for dropped ones when ``fill_dropped``.
    dropped_frame_ids : unwrapped ids missing from the sequence (never delivered, dropped by a
        queue overrun, or delivered too late to be put in order).
    incomplete_frame_ids : ids stored with a non-ok status (partial data).
    late_frame_ids : ids that arrived after later frames had been written (counted as dropped).
    duplicate_frame_ids : ids delivered again after the first copy (not stored twice).
    n_unidentified : buffers without frame id or timestamp (lossy GigE: leader lost); their
        frames are among the dropped ids. Not counted in ``frames_received``.
    stream_stats : Aravis stream counters (n_completed_buffers, n_underruns, n_missing_packets...).
    settings : the settings read back from the device.
    frames_in_store : frames (placeholders included) readable in the store once its writer closed;
        after a write error, the whole chunks written before it. None: the store could not be
        closed (its frame index is missing).
    """

    camera: str
    device_id: str
    frames_received: int
    frames_stored: int
    n_placeholders: int
    dropped_frame_ids: tuple
    incomplete_frame_ids: tuple
    late_frame_ids: tuple
    duplicate_frame_ids: tuple
    n_unidentified: int
    n_queue_overruns: int
    first_frame_id: int | None
    last_frame_id: int | None
    stream_stats: dict
    settings: dict
    frames_in_store: int | None = None

    @property
    def n_underruns(self) -> int:
        return int(self.stream_stats.get("n_underruns", 0))


@dataclass(frozen=True)
class AcquisitionSummary:
    """The outcome of :func:`acquire`.

    stopped_by : ``n_frames``, ``seconds``, ``stop_event``, ``interrupt`` (Ctrl-C) or ``error``.
    mb_per_s : image bytes received per second of acquisition, all cameras.
    """

    frames_path: str
    cameras: dict
    duration_s: float
    n_bytes: int
    mb_per_s: float
    stopped_by: str
    error: str = ""

    @property
    def frames_received(self) -> int:
        return sum(c.frames_received for c in self.cameras.values())

    @property
    def frames_stored(self) -> int:
        return sum(c.frames_stored for c in self.cameras.values())

    @property
    def n_dropped(self) -> int:
        return sum(len(c.dropped_frame_ids) for c in self.cameras.values())

    @property
    def n_incomplete(self) -> int:
        return sum(len(c.incomplete_frame_ids) for c in self.cameras.values())

    @property
    def n_underruns(self) -> int:
        return sum(c.n_underruns for c in self.cameras.values())

    @property
    def ok(self) -> bool:
        """No error, no dropped, incomplete or overrun frame and no buffer underrun."""
        return not (self.error or self.n_dropped or self.n_incomplete or self.n_underruns
                    or any(c.n_queue_overruns for c in self.cameras.values()))

    def report(self) -> str:
        lines = [f"{self.frames_received} frames in {self.duration_s:.2f} s "
                 f"({self.mb_per_s:.1f} MB/s), stopped by {self.stopped_by}"]
        for c in self.cameras.values():
            lines.append(
                f"  {c.camera} ({c.device_id}): {c.frames_received} received, {c.frames_stored} stored"
                f", {len(c.dropped_frame_ids)} dropped, {len(c.incomplete_frame_ids)} incomplete"
                f", {c.n_underruns} underruns, {c.n_queue_overruns} queue overruns"
                + (f"; {c.frames_in_store} readable in the store" if self.error else ""))
        if self.error:
            lines.append(f"  stopped on an error: {self.error}")
        return "\n".join(lines)

    @property
    def frames_kept(self) -> int | None:
        """Frames readable in the store, all cameras; None when a camera's store could not be closed."""
        kept = [c.frames_in_store for c in self.cameras.values()]
        return None if any(k is None for k in kept) else sum(kept)


class AcquisitionError(DicvdError):
    """An acquisition that stopped on an error after a clean shutdown; ``summary`` says what was
    received and what the store holds (:attr:`AcquisitionSummary.frames_kept`), so the caller
    can keep and publish those frames rather than lose them."""

    def __init__(self, summary: AcquisitionSummary):
        kept = summary.frames_kept
        what = (f"{kept} frames kept in {summary.frames_path}" if kept is not None else
                f"the frames written so far are in {summary.frames_path}, but its frame index could "
                "not be written")
        super().__init__(f"acquire: stopped on an error ({summary.error}); {what}")
        self.summary = summary



# ---------------------------------------------------------------------------------------------
# Discovery and configuration


def list_cameras(fake: bool = False) -> list[CameraInfo]:
    """Discover cameras on all Aravis interfaces (GigE Vision, USB3 Vision; ``fake`` adds Fake_1).

    Examples
    --------
    >>> [c.device_id for c in list_cameras(fake=True)]     # doctest: +SKIP
    ['Fake_1']
    """
    Aravis = _aravis()
    if fake:
        Aravis.enable_interface("Fake")
    Aravis.update_device_list()
    out = []
    for i in range(Aravis.get_n_devices()):
        out.append(CameraInfo(Aravis.get_device_id(i) or "", Aravis.get_device_vendor(i) or "",
                              Aravis.get_device_model(i) or "", Aravis.get_device_serial_nbr(i) or "",
                              Aravis.get_device_address(i) or "", Aravis.get_device_protocol(i) or "",
                              Aravis.get_device_physical_id(i) or ""))
    return out


def host_interfaces() -> dict[str, list[str]]:
    """IPv4 addresses of this host's network interfaces, ``{name: [address, ...]}`` (for messages)."""
    try:
        import psutil
    except ImportError:  # names are a help in messages, not a need
        return {}
    return {name: [a.address for a in addrs if a.family == socket.AF_INET]
            for name, addrs in psutil.net_if_addrs().items()}


def route_source(address: str) -> str:
    """The local address the kernel sends to ``address`` from: the host interface on its route.

    A connected UDP socket sends nothing; ``getsockname`` gives the source address the routing
    table picked. The camera's answers and stream come back to this interface.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect((address, GVCP_PORT))
        return s.getsockname()[0]


def _interface_name(address: str, interfaces: dict[str, list[str]]) -> str:
    return next((name for name, addrs in interfaces.items() if address in addrs), "?")


def _is_ipv4(text: str) -> bool:
    try:
        return isinstance(ipaddress.ip_address(text), ipaddress.IPv4Address)
    except ValueError:
        return False


def _open_device(Aravis, device_id: str, tried: list[str]):
    """Open ``device_id`` (id, MAC, IP address or Fake_N) as an Aravis.Camera; append to ``tried``
    what was attempted, for the messages of a failure or of a camera that sends nothing."""
    from gi.repository import GLib
    if device_id.startswith("Fake_"):
        Aravis.enable_interface("Fake")
        tried.append("Aravis' built-in Fake interface")
        try:
            return Aravis.Camera.new(device_id)
        except GLib.Error as e:
            tried.append(f"Fake interface: {e.message}")
            raise _not_found(device_id, tried) from None
    if _is_ipv4(device_id):
        return _open_gv(Aravis, device_id, tried)
    found = list_cameras()
    match = [c for c in found if device_id in (c.device_id, c.physical_id, f"{c.vendor}-{c.serial}")]
    if match:
        c = match[0]
        tried.append(f"discovery found {c.device_id!r} ({c.protocol}) at {c.address or '-'}")
        if c.protocol == "GigEVision" and c.address:
            return _open_gv(Aravis, c.address, tried, device_id)
    else:
        tried.append(f"discovery on all interfaces found {[c.device_id for c in found]}")
    try:  # USB3 Vision, or an id only Aravis knows (a GigE user-defined name)
        cam = Aravis.Camera.new(device_id)
    except GLib.Error as e:
        tried.append(f"Aravis open of {device_id!r}: {e.message}")
        raise _not_found(device_id, tried, found) from None
    tried.append(f"opened by Aravis as {device_id!r}")
    if cam.is_gv_device():  # Aravis chose the interface: make sure it is the routed one
        dev = cam.get_device()
        address = dev.get_device_address().get_address().to_string()
        chosen = dev.get_interface_address().get_address().to_string()
        if chosen != route_source(address):
            tried.append(f"Aravis chose host interface {chosen}, not the route to {address}: reopened")
            del cam, dev
            return _open_gv(Aravis, address, tried, device_id)
    return cam


def _open_gv(Aravis, address: str, tried: list[str], name: str | None = None):
    """Open the GigE Vision camera at ``address`` (``name`` in messages) through the host
    interface routed to it."""
    name = name or address
    from gi.repository import Gio, GLib
    interfaces = host_interfaces()
    try:
        local = route_source(address)
    except OSError as e:
        tried.append(f"no route to {address} ({e.strerror})")
        raise _not_found(name, tried) from None
    tried.append(f"GigE Vision at {address} through host interface {local} "
                 f"({_interface_name(local, interfaces)}, the kernel's route to it)")
    try:
        dev = Aravis.GvDevice.new(Gio.InetAddress.new_from_string(local),
                                  Gio.InetAddress.new_from_string(address))
        return Aravis.Camera.new_with_device(dev)
    except GLib.Error as e:
        tried.append(f"{address}: {e.message}")
        raise _not_found(name, tried) from None


def _not_found(device_id, tried, found=None) -> DicvdError:
    if not found:
        try:
            found = list_cameras()
        except Exception:  # the message matters more than the listing
            found = []
    ids = [c.device_id for c in found]
    return DicvdError(f"camera {device_id!r}: cannot open it; tried: {'; '.join(tried)}; cameras found: "
                      f"{ids} (check the id with `dicvd acquire --list`, the cable/network, or that no "
                      "other program holds it)")


def open_camera(device_id: str, config: CameraConfig = CameraConfig(), tried: list[str] | None = None):
    """Open a camera and apply ``config``; returns (Aravis.Camera, settings read back).

    ``tried`` (a list) receives what was attempted: discovery, the address and host interface.

    Raises
    ------
    DicvdError naming the camera and setting: unknown device (with what was tried and the
    discovered ones), pixel format or trigger source the device lacks, region or exposure out of
    bounds.
    """
    Aravis = _aravis()
    from gi.repository import GLib
    tried = [] if tried is None else tried
    cam = _open_device(Aravis, device_id, tried)
    what = f"camera {device_id!r}"
    try:
        _configure(Aravis, cam, config, what)
    except GLib.Error as e:
        raise DicvdError(f"{what}: the device refused a setting ({e.message})") from None
    return cam, _readback(cam)


def _configure(Aravis, cam, cfg: CameraConfig, what):
    if cfg.pixel_format not in PIXEL_FORMATS:
        raise DicvdError(f"{what}: pixel_format {cfg.pixel_format!r}; dicvd stores {sorted(PIXEL_FORMATS)}")
    if cfg.trigger not in TRIGGER_MODES:
        raise DicvdError(f"{what}: trigger {cfg.trigger!r}; use one of {TRIGGER_MODES}")
    formats = cam.dup_available_pixel_formats_as_strings() or []
    if cfg.pixel_format not in formats:
        raise DicvdError(f"{what}: pixel format {cfg.pixel_format!r} not offered; the device has {formats}")
    try:
        cam.set_acquisition_mode(Aravis.AcquisitionMode.CONTINUOUS)
    except Exception:  # some devices have no AcquisitionMode: continuous is their only mode
        pass
    cam.set_pixel_format_from_string(cfg.pixel_format)
    if cfg.width_px or cfg.height_px:
        x0, y0, w0, h0 = cam.get_region()
        w, h = cfg.width_px or w0, cfg.height_px or h0
        for name, v, bounds, inc in (("width_px", w, cam.get_width_bounds(), cam.get_width_increment()),
                                     ("height_px", h, cam.get_height_bounds(), cam.get_height_increment())):
            lo, hi = bounds
            if not lo <= v <= hi or (inc > 1 and v % inc):
                raise DicvdError(f"{what}: {name}={v} not possible; the device allows {lo}..{hi} "
                                 f"in steps of {inc}")
        sw, sh = cam.get_sensor_size()
        if cfg.offset_x_px + w > sw or cfg.offset_y_px + h > sh:
            raise DicvdError(f"{what}: region {w}x{h}+{cfg.offset_x_px}+{cfg.offset_y_px} outside the "
                             f"{sw}x{sh} sensor")
        cam.set_region(cfg.offset_x_px, cfg.offset_y_px, w, h)
    _set_bounded(what, "exposure_us", cfg.exposure_us, "us", cam.is_exposure_time_available,
                 cam.get_exposure_time_bounds, cam.set_exposure_time)
    _set_bounded(what, "gain_db", cfg.gain_db, "dB", cam.is_gain_available, cam.get_gain_bounds, cam.set_gain)
    _set_trigger(cam, cfg, what)
    if cfg.trigger == "free" and cfg.frame_rate_hz and cam.is_frame_rate_available():
        lo, hi = cam.get_frame_rate_bounds()
        if not lo <= cfg.frame_rate_hz <= hi:
            raise DicvdError(f"{what}: frame_rate_hz={cfg.frame_rate_hz} outside {lo}..{hi}")
        cam.set_frame_rate(float(cfg.frame_rate_hz))
    if cam.is_gv_device():
        if cfg.packet_size:
            cam.gv_set_packet_size(int(cfg.packet_size))
        else:
            try:  # the largest packet the network path allows: fewer packets, less CPU
                cam.gv_auto_packet_size()
            except Exception:
                pass
        if cfg.packet_delay_ns is not None:
            cam.gv_set_packet_delay(int(cfg.packet_delay_ns))


def _set_bounded(what, name, value, unit, available, bounds, setter) -> None:
    """Set a bounded camera feature (exposure, gain) or say why it cannot be."""
    if value is None:
        return
    if not available():
        raise DicvdError(f"{what}: {name.rsplit('_', 1)[0]} cannot be set on this device; leave {name} unset")
    lo, hi = bounds()
    if not lo <= value <= hi:
        raise DicvdError(f"{what}: {name}={value} outside {lo}..{hi} {unit}")
    setter(float(value))


def _set_trigger(cam, cfg: CameraConfig, what):
    """Set the GenICam trigger features the device has (FrameStart selector)."""
    dev = cam.get_device()

    def has(f):
        return dev.is_feature_available(f)

    def set_enum(f, value):
        options = cam.dup_available_enumerations_as_strings(f) or []
        if value not in options:
            raise DicvdError(f"{what}: {f}={value!r} not offered; the device has {options}")
        dev.set_string_feature_value(f, value)

    if not has("TriggerMode"):
        if cfg.trigger != "free":
            raise DicvdError(f"{what}: the device has no TriggerMode; use trigger='free'")
        return
    if has("TriggerSelector") and "FrameStart" in (cam.dup_available_enumerations_as_strings("TriggerSelector") or []):
        dev.set_string_feature_value("TriggerSelector", "FrameStart")
    if cfg.trigger == "free":
        dev.set_string_feature_value("TriggerMode", "Off")
        return
    source = "Software" if cfg.trigger == "software" else cfg.trigger_source
    set_enum("TriggerSource", source)
    if has("TriggerActivation"):
        set_enum("TriggerActivation", cfg.trigger_activation)
    dev.set_string_feature_value("TriggerMode", "On")


def _readback(cam) -> dict:
    dev = cam.get_device()
    x, y, w, h = cam.get_region()
    s = {"region": [int(x), int(y), int(w), int(h)], "pixel_format": cam.get_pixel_format_as_string(),
         "model": cam.get_model_name() or "", "vendor": cam.get_vendor_name() or "",
         "serial": cam.get_device_serial_number() or "", "payload_bytes": int(cam.get_payload())}
    for key, fn in (("frame_rate_hz", cam.get_frame_rate), ("exposure_us", cam.get_exposure_time),
                    ("gain_db", cam.get_gain)):
        try:
            s[key] = float(fn())
        except Exception:
            pass
    for f in ("TriggerMode", "TriggerSource", "TriggerActivation"):
        if dev.is_feature_available(f):
            s[f] = dev.get_string_feature_value(f)
    if cam.is_gv_device():
        s["packet_size"] = int(cam.gv_get_packet_size())
        s["packet_delay_ns"] = int(cam.gv_get_packet_delay())
    return s


def _stream(Aravis, cam, cfg: CameraConfig, what):
    from gi.repository import GLib
    try:
        stream = cam.create_stream(None, None)
    except GLib.Error as e:
        hint = ("; another program (or a previous run, until its heartbeat times out after a few "
                "seconds) controls the camera" if "privilege" in (e.message or "").lower() else "")
        raise DicvdError(f"{what}: cannot open a stream ({e.message}){hint}") from None
    if stream is None:
        raise DicvdError(f"{what}: cannot open a stream")
    if isinstance(stream, Aravis.GvStream):
        stream.set_property("packet-resend", Aravis.GvStreamPacketResend.ALWAYS if cfg.packet_resend
                            else Aravis.GvStreamPacketResend.NEVER)
        if cfg.socket_buffer_bytes:
            stream.set_property("socket-buffer", Aravis.GvStreamSocketBuffer.FIXED)
            stream.set_property("socket-buffer-size", int(cfg.socket_buffer_bytes))
        if cfg.frame_retention_ms is not None:
            # how long an incomplete frame is held for missing packets before it is delivered
            stream.set_property("frame-retention", int(cfg.frame_retention_ms * 1e3))
    payload = cam.get_payload()
    for _ in range(n_buffers(cfg, payload)):
        stream.push_buffer(Aravis.Buffer.new_allocate(payload))
    return stream


def n_buffers(cfg: CameraConfig, payload_bytes: int) -> int:
    """Buffers per stream: ``cfg.n_buffers``, or 0.25 s of frames within 64..256 MB.

    Examples
    --------
    >>> n_buffers(CameraConfig(frame_rate_hz=1000.0), 640 * 480)
    250
    >>> n_buffers(CameraConfig(), 2448 * 2048)   # 5 MP: capped by memory
    53
    """
    if cfg.n_buffers:
        return int(cfg.n_buffers)
    want = max(64, int(np.ceil(0.25 * (cfg.frame_rate_hz or 0))))
    return int(max(8, min(want, (256 << 20) // max(payload_bytes, 1))))


def stream_statistics(stream) -> dict:
    """All of a stream's counters (``get_n_infos``/``get_info_*``), else ``get_statistics()``."""
    out = {}
    try:
        for i in range(stream.get_n_infos()):
            name = stream.get_info_name(i)
            tname = stream.get_info_type(i).name
            out[name] = (int(stream.get_info_uint64(i)) if tname in ("guint64", "gint64", "guint")
                         else float(stream.get_info_double(i)))
    except AttributeError:
        n_completed, n_failures, n_underruns = stream.get_statistics()
        out = {"n_completed_buffers": int(n_completed), "n_failures": int(n_failures),
               "n_underruns": int(n_underruns)}
    return out


# ---------------------------------------------------------------------------------------------
# Acquisition


class _Camera:
    """One camera's stream, grabber thread, queue and writer thread."""

    def __init__(self, Aravis, name, device_id, cfg, frames_path, store_config, n_frames, on_frame=None):
        self.Aravis, self.name, self.device_id, self.cfg = Aravis, name, device_id, cfg
        self.on_frame = on_frame
        self.tried: list[str] = []
        self.cam, self.settings = open_camera(device_id, cfg, self.tried)
        x, y, w, h = self.settings["region"]
        self.shape_hw = (h, w)
        self.dtype = np.dtype(PIXEL_FORMATS[cfg.pixel_format])
        self.frame_bytes = w * h * self.dtype.itemsize
        self.stream = _stream(Aravis, self.cam, cfg, f"camera {device_id!r}")
        self.frames_path, self.store_config = frames_path, store_config
        self.n_target = n_frames
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.queued_bytes = 0
        self.lock = threading.Lock()
        self.received = 0
        self.n_bytes = 0
        self.overruns = 0
        self.unidentified = 0
        self.done = threading.Event()
        self.error: BaseException | None = None
        self.close_error: BaseException | None = None
        self.in_store: int | None = None  # frames (with placeholders) readable in the store
        self.closed = False
        self.armed = False
        ok = Aravis.BufferStatus
        self.ok_status = ok.SUCCESS
        self.status_code = {ok.SUCCESS: STATUS_CODE["ok"], ok.MISSING_PACKETS: STATUS_CODE["incomplete"],
                            ok.WRONG_PACKET_ID: STATUS_CODE["incomplete"],
                            ok.ABORTED: STATUS_CODE["incomplete"], ok.TIMEOUT: STATUS_CODE["timeout"],
                            ok.SIZE_MISMATCH: STATUS_CODE["size-mismatch"]}
        # writer-side results
        self.stored = 0
        self.placeholders = 0
        self.dropped: list[int] = []
        self.incomplete: list[int] = []
        self.late: list[int] = []
        self.duplicates: list[int] = []
        self.first_id = self.last_id = None

    # -- grabber side (never touches the disk) --
    def handle(self, buf) -> None:
        status = buf.get_status()
        code = self.status_code.get(status)
        if code is None:  # cleared / filling / unknown: a buffer that never held a frame
            self.stream.push_buffer(buf)
            return
        fid, t_dev, t_sys = buf.get_frame_id(), buf.get_timestamp(), buf.get_system_timestamp()
        if fid == 0 and t_dev == 0 and status != self.ok_status:
            # a lossy GigE stream can close a buffer that never got a leader: no frame id, no
            # timestamp, so no place in the sequence. Count it; its frame shows as a gap.
            self.unidentified += 1
            self.stream.push_buffer(buf)
            return
        data = None
        with self.lock:
            room = self.queued_bytes + self.frame_bytes <= self.cfg.max_queue_mb * 1e6
            if room:
                self.queued_bytes += self.frame_bytes
        if room:
            # a copy either way: the buffer goes straight back to the pool. Incomplete buffers
            # have no image part (Aravis only describes complete ones), so take the raw payload:
            # what arrived, with the previous content of the buffer where packets are missing
            try:
                data = buf.get_image_data() if status == self.ok_status else None
                if not data:
                    data = buf.get_data() or b""
            except Exception:
                data = b""
        self.stream.push_buffer(buf)
        if data is None:
            self.overruns += 1
        self.received += 1
        self.n_bytes += self.frame_bytes
        self.queue.put((fid, t_dev, t_sys, code, data))
        if self.on_frame is not None and data and code == STATUS_CODE["ok"]:
            # live consumers (dicvd live) see complete frames as they arrive; they must not block
            self.on_frame(self.name, np.frombuffer(data, self.dtype).reshape(self.shape_hw), fid, t_dev)
        if self.n_target is not None and self.received >= self.n_target:
            self.done.set()

    def grab(self, stop: threading.Event) -> None:
        self.stats_start = stream_statistics(self.stream)
        try:
            while not stop.is_set() and not self.done.is_set():
                buf = self.stream.timeout_pop_buffer(100_000)  # 0.1 s, to notice stop quickly
                # once holding the GIL, take every buffer already waiting: under contention a
                # thread may wait a switch interval for the GIL, so one buffer per wake-up would
                # cap the rate at ~1/switch-interval
                while buf is not None:
                    self.handle(buf)
                    if self.done.is_set():
                        break
                    buf = self.stream.try_pop_buffer()
        except BaseException as e:  # reported by the main thread
            self.error = e
            self.done.set()
        # counters over the acquisition window only: Aravis' fake stream generates frames (and
        # counts underruns) from stream creation until it is destroyed, not just while we grab
        end = stream_statistics(self.stream)
        self.stats_window = {k: v - self.stats_start.get(k, 0) for k, v in end.items()}

    def drain(self) -> None:
        """Frames Aravis completed before acquisition stopped (and only those: the fake stream
        keeps generating frames until it is destroyed, so "until empty" may never come)."""
        _, n_output = self.stream.get_n_buffers()
        for _ in range(n_output):
            if self.n_target is not None and self.received >= self.n_target:
                break
            buf = self.stream.try_pop_buffer()
            if buf is None:
                break
            self.handle(buf)

    # -- writer side --
    def write(self) -> None:
        """Write queued frames until the end marker, then close the writer (the final flush):
        here rather than in the main thread, so that shutdown waits for all of it with a bound."""
        try:
            self._write()
            self.in_store = self.writer.close()
            self.closed = True
        except BaseException as e:
            self.error = e
            try:  # a failed write (a full disk) must not cost the frames already on disk
                self.in_store = self.writer.close_partial()
            except BaseException as e2:
                self.close_error = e2

    @property
    def silent(self) -> bool:
        """No buffer at all came from this camera yet (not even an incomplete one)."""
        return self.received + self.unidentified == 0

    def progress(self) -> int:
        """A counter that moves while this camera's threads work (for the shutdown's stall watch)."""
        return self.received + self.stored + self.placeholders + int(self.closed)

    def _write(self) -> None:
        writer = self.writer
        heap: list = []
        seq = 0
        prev_raw = prev_uid = None
        next_uid = None
        blank = np.zeros(self.shape_hw, self.dtype)
        # a buffer can be held by Aravis while every other buffer of the pool cycles, so a frame
        # can arrive up to n_buffers frames late: hold one more than that before writing
        window = n_buffers(self.cfg, self.frame_bytes) + 2
        seen: set[int] = set()

        def emit(uid, t_dev, t_sys, code, data):
            nonlocal next_uid
            if next_uid is not None and uid < next_uid:
                # arrived after later frames were written: its slot is a placeholder already
                self.late.append(uid)
                return
            if next_uid is not None and uid > next_uid:
                gap = range(next_uid, uid)
                self.dropped.extend(gap)
                if self.cfg.fill_dropped and len(gap) <= MAX_FILL_GAP:
                    for g in gap:
                        writer.append(blank, frame_id=[g], t_device_ns=[0], t_system_ns=[0],
                                      status=[STATUS_CODE["missing"]])
                        self.placeholders += 1
            if data is None:  # dropped by a queue overrun
                self.dropped.append(uid)
                if self.cfg.fill_dropped:
                    writer.append(blank, frame_id=[uid], t_device_ns=[t_dev], t_system_ns=[t_sys],
                                  status=[STATUS_CODE["missing"]])
                    self.placeholders += 1
            else:
                img = np.frombuffer(data, self.dtype)
                if img.size != blank.size:  # short or long payload: keep what fits, flag it
                    full = np.zeros(blank.size, self.dtype)
                    full[:min(img.size, blank.size)] = img[:blank.size]
                    img, code = full, code or STATUS_CODE["size-mismatch"]
                writer.append(img.reshape(self.shape_hw), frame_id=[uid], t_device_ns=[t_dev],
                              t_system_ns=[t_sys], status=[code])
                self.stored += 1
                if code:
                    self.incomplete.append(uid)
            if self.first_id is None:
                self.first_id = uid
            self.last_id = uid
            next_uid = uid + 1

        while True:
            item = self.queue.get()
            if item is None:
                break
            fid, t_dev, t_sys, code, data = item
            if data is not None:
                with self.lock:
                    self.queued_bytes -= self.frame_bytes
            uid = _unwrap_step(prev_raw, prev_uid, fid)
            prev_raw, prev_uid = fid, uid
            if uid in seen:  # the same frame delivered twice (seen with lossy GigE): keep one
                self.duplicates.append(uid)
                continue
            seen.add(uid)
            heapq.heappush(heap, (uid, seq, t_dev, t_sys, code, data))
            seq += 1
            # buffers with missing packets can complete after later frames: hold a window of
            # frames and write the lowest id, so the store is in frame order
            while len(heap) > window:
                uid_, _, *rest = heapq.heappop(heap)
                emit(uid_, *rest)
        while heap:
            uid_, _, *rest = heapq.heappop(heap)
            emit(uid_, *rest)

    def summary(self) -> CameraSummary:
        return CameraSummary(
            camera=self.name, device_id=self.device_id, frames_received=self.received,
            frames_stored=self.stored, n_placeholders=self.placeholders,
            dropped_frame_ids=tuple(int(i) for i in self.dropped),
            incomplete_frame_ids=tuple(int(i) for i in self.incomplete),
            late_frame_ids=tuple(int(i) for i in self.late),
            duplicate_frame_ids=tuple(int(i) for i in self.duplicates),
            n_unidentified=self.unidentified, n_queue_overruns=self.overruns,
            first_frame_id=self.first_id, last_frame_id=self.last_id,
            stream_stats=getattr(self, "stats_window", {}), settings=self.settings,
            frames_in_store=self.in_store)


def _unwrap_step(prev_raw, prev_uid, raw) -> int:
    """Unwrapped id of ``raw`` given the previous raw id and its unwrapped value.

    16-bit GigE Vision block ids run 1..65535 and wrap to 1 (0 is never used); larger ids
    (GigE Vision 2 extended ids, USB3) do not wrap.
    """
    raw = int(raw)
    if prev_raw is None:
        return raw
    if raw > 65535 or prev_raw > 65535:
        return prev_uid + (raw - prev_raw)
    step = (raw - prev_raw) % 65535
    if step > 65535 // 2:
        step -= 65535
    return prev_uid + step


def _camera_names(camera_ids) -> dict[str, str]:
    if isinstance(camera_ids, str):
        camera_ids = [camera_ids]
    if isinstance(camera_ids, Mapping):
        return {str(k): str(v) for k, v in camera_ids.items()}
    ids = list(camera_ids)
    if not ids:
        raise DicvdError("acquire: give at least one camera id")
    names = ["left", "right"] if len(ids) == 2 else (["left"] if len(ids) == 1 else
                                                    [f"cam{i}" for i in range(len(ids))])
    return dict(zip(names, ids))


_stop_request: threading.Event | None = None  # the event of the active ctrl_c_stops


@contextlib.contextmanager
def ctrl_c_stops():
    """While inside, Ctrl-C (SIGINT) sets the yielded Event instead of raising KeyboardInterrupt.

    Why: Python raises KeyboardInterrupt in whatever Python code the main thread runs when the
    signal is handled, and some of that code is run from C that swallows exceptions: during
    ``import gi``, PyGObject imports its cairo module from ``_gi.register_foreign()`` and clears
    any error, finalizers and callbacks drop theirs. A Ctrl-C landing there during start-up was
    lost and the acquisition ran for ever; one landing in zarr or in ``Thread.start`` escaped
    with the cameras streaming and the writers unclosed. A flag the acquisition loop polls can
    be neither lost nor raised half-way through a write. Nested uses share one event (``record``
    keeps Ctrl-C during its publish too). Outside the main thread, where Python handles no
    signals, or when SIGINT is ignored (``nohup``), it only yields a fresh event.
    """
    global _stop_request
    if _stop_request is not None:
        yield _stop_request
        return
    event = threading.Event()
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is not threading.main_thread() or previous is signal.SIG_IGN:
        yield event
        return

    def request_stop(signum, frame):  # runs in the main thread between two bytecodes: only a flag
        event.set()

    signal.signal(signal.SIGINT, request_stop)
    _stop_request = event
    try:
        yield event
    finally:
        _stop_request = None
        signal.signal(signal.SIGINT, previous if previous is not None else signal.default_int_handler)


def acquire(camera_ids, frames_path, n_frames: int | None = None, seconds: float | None = None,
            config: CameraConfig = CameraConfig(), stop_event: threading.Event | None = None,
            progress: Callable[[str, int, int | None], None] | None = None,
            store_config: FrameStoreConfig = FrameStoreConfig(),
            on_frame: Callable[[str, np.ndarray, int, int], None] | None = None) -> AcquisitionSummary:
    """Acquire frames from one camera or a stereo pair into ``frames_path``.

    Parameters
    ----------
    camera_ids : an Aravis device id, a list of them (two: ``left``, ``right``), or a mapping
        ``{camera_name: device_id}`` (the spec's ``frames: {left: {camera: ID}}``).
    frames_path : the ``frames.zarr`` to write (created if missing; cameras must be new in it).
    n_frames : stop when every camera has delivered this many frames.
    seconds : stop after this long. With neither, run until ``stop_event`` or Ctrl-C.
    config : camera and stream settings (:class:`CameraConfig`), with the start-up timeout.
    stop_event : set it (from any thread) to stop; everything received is kept.
    progress : ``progress(camera, frames_received, n_frames)``, about 5 times a second.
    store_config : zarr chunking / compression.
    on_frame : ``on_frame(camera, image, frame_id, t_device_ns)`` for every complete frame, from
        the grabber thread as it arrives (a live display or estimator): it must return at once,
        e.g. by putting the frame on a queue that drops when full.

    Returns
    -------
    AcquisitionSummary. Ctrl-C at any moment (opening the cameras, before the first frame,
    mid-stream, during the final flush) returns one too (``stopped_by='interrupt'``) after a
    clean stop that keeps every frame received: see :func:`ctrl_c_stops`.

    Raises
    ------
    DicvdError before writing anything for an unknown camera or an impossible setting (naming
    what was tried); after a clean stop when a camera sent no frame within
    ``config.startup_timeout_s`` (naming the camera, its address and host interface, what the
    stream received), or when a grabber or writer thread failed (frames kept).

    Examples
    --------
    >>> s = acquire({"left": "Fake_1"}, "frames.zarr", seconds=2.0,
    ...             config=CameraConfig(width_px=640, height_px=480, frame_rate_hz=300))  # doctest: +SKIP
    >>> print(s.report())                                                               # doctest: +SKIP
    """
    with ctrl_c_stops() as interrupted:
        return _acquire(camera_ids, Path(frames_path), n_frames, seconds, config, stop_event, progress,
                        store_config, on_frame, interrupted)


def _acquire(camera_ids, frames_path, n_frames, seconds, config, stop_event, progress, store_config,
             on_frame, interrupted) -> AcquisitionSummary:
    Aravis = _aravis()
    from gi.repository import GLib
    names = _camera_names(camera_ids)
    if n_frames is not None and n_frames <= 0:
        raise DicvdError(f"acquire: n_frames={n_frames}; give a positive number")
    timeout_s = config.startup_timeout_s
    if timeout_s is not None and not timeout_s > 0:
        raise DicvdError(f"acquire: startup_timeout_s={timeout_s}; give a positive number of seconds")
    if frames_path.exists():
        import zarr
        clash = sorted(set(names) & set(zarr.open_group(str(frames_path), mode="r").array_keys()))
        if clash:
            raise DicvdError(f"{frames_path}: cameras {clash} already have frames; write a new store")
    cams = [_Camera(Aravis, name, dev, config, frames_path, store_config, n_frames, on_frame)
            for name, dev in names.items()]  # opens and configures all before writing anything
    for c in cams:
        c.writer = FrameWriter(frames_path, c.name, c.shape_hw, c.dtype, store_config,
                               attrs={"device_id": c.device_id, "settings": c.settings,
                                      "trigger": config.trigger})
    stop = threading.Event()
    for c in cams:
        c.write_thread = threading.Thread(target=c.write, name=f"dicvd-write-{c.name}", daemon=True)
        c.grab_thread = threading.Thread(target=c.grab, args=(stop,), name=f"dicvd-grab-{c.name}",
                                         daemon=True)
    stopped_by = "interrupt"
    trigger_thread = None
    t_start = time.perf_counter()
    try:
        for c in cams:
            c.write_thread.start()
        if not interrupted.is_set():  # a Ctrl-C while opening: stop before grabbing anything
            for c in cams:
                c.grab_thread.start()
            # arm every camera before the first trigger, so a stereo pair sees the same pulses
            for c in cams:
                try:
                    c.armed = True
                    c.cam.start_acquisition()
                except GLib.Error as e:
                    raise DicvdError(f"camera {c.device_id!r}: cannot start acquisition ({e.message}); "
                                     f"tried: {'; '.join(c.tried)}") from None
            if config.trigger == "software":
                trigger_thread = threading.Thread(target=_software_trigger,
                                                  args=(cams, config.frame_rate_hz or 100.0, stop),
                                                  name="dicvd-soft-trigger", daemon=True)
                trigger_thread.start()
            t_start = time.perf_counter()
            stopped_by = _watch(cams, n_frames, seconds, timeout_s, stop_event, interrupted, progress,
                                t_start)
    except KeyboardInterrupt:  # only where ctrl_c_stops could not take SIGINT over
        stopped_by = "interrupt"
    finally:
        stop.set()
        problems = _shutdown(cams, trigger_thread)
    duration = time.perf_counter() - t_start
    if progress:
        for c in cams:
            progress(c.name, c.received, n_frames)
    errors = [f"{c.name}: {type(c.error).__name__}: {c.error}" for c in cams if c.error] + problems
    n_bytes = sum(c.n_bytes for c in cams)
    summary = AcquisitionSummary(str(frames_path), {c.name: c.summary() for c in cams}, duration,
                                 n_bytes, n_bytes / 1e6 / duration if duration > 0 else 0.0,
                                 stopped_by, "; ".join(errors))
    if stopped_by == "startup-timeout":
        raise DicvdError(_startup_failure(cams, config, summary))
    if errors:
        raise AcquisitionError(summary)
    return summary


def _watch(cams, n_frames, seconds, timeout_s, stop_event, interrupted, progress, t_start) -> str:
    """Wait for a stop condition; returns what stopped the acquisition."""
    last_progress = 0.0
    while True:
        now = time.perf_counter()
        if interrupted.is_set():
            return "interrupt"
        if all(c.done.is_set() for c in cams):
            return "error" if any(c.error for c in cams) else "n_frames"
        if stop_event is not None and stop_event.is_set():
            return "stop_event"
        if seconds is not None and now - t_start >= seconds:
            return "seconds"
        if any(c.error for c in cams):
            return "error"
        if timeout_s is not None and now - t_start >= timeout_s and any(c.silent for c in cams):
            return "startup-timeout"
        if progress and now - last_progress > 0.2:
            for c in cams:
                progress(c.name, c.received, n_frames)
            last_progress = now
        interrupted.wait(0.01)  # wakes at once on Ctrl-C


def _startup_failure(cams, cfg: CameraConfig, summary: AcquisitionSummary) -> str:
    """The message of a start-up timeout: which camera, where it was looked for, what arrived."""
    interfaces = host_interfaces()
    lines = []
    for c in (c for c in cams if c.silent):
        st = summary.cameras[c.name].stream_stats
        packets = st.get("n_received_packets")
        what = f"camera {c.device_id!r} ({c.name}) sent no frame within {cfg.startup_timeout_s:g} s"
        if packets == 0:
            what += ": not one stream packet arrived"
        elif packets:
            what += (f": {packets} stream packets arrived but completed no frame "
                     f"({st.get('n_ignored_packets', 0)} ignored, {st.get('n_missing_packets', 0)} missing)")
        tried = list(c.tried)
        if c.cam.is_gv_device():
            local = c.cam.get_device().get_interface_address().get_address().to_string()
            port = c.stream.get_port() if hasattr(c.stream, "get_port") else "?"
            tried.append(f"stream to {local}:{port} in packets of {c.settings.get('packet_size', '?')} B")
        trigger = (f"hardware trigger on {cfg.trigger_source} ({cfg.trigger_activation}): the camera "
                   "waits for a pulse there" if cfg.trigger == "hardware" else f"{cfg.trigger} trigger")
        lines.append(f"{what}. Tried: {'; '.join(tried)}; {trigger}.")
    hosts = ", ".join(f"{n} {'/'.join(a)}" for n, a in sorted(interfaces.items()) if a)
    kept = summary.frames_stored
    hint = ("check the trigger wiring and that the trigger runs" if cfg.trigger == "hardware" else
            "check the cable/network (firewall, packet size) and that no other program streams from it")
    return (" ".join(lines) + (f" Host interfaces: {hosts}." if hosts else "")
            + f" Acquisition stopped; {hint}, or give a longer start-up timeout (--startup-timeout S)."
            + (f" {kept} frames of the other cameras are in {summary.frames_path}." if kept else ""))


def _software_trigger(cams, rate_hz, stop):
    """Fire TriggerSoftware on every camera at ``rate_hz``: one shared trigger for the rig."""
    period = 1.0 / rate_hz
    t_next = time.perf_counter()
    while not stop.is_set() and not all(c.done.is_set() for c in cams):
        for c in cams:
            c.cam.software_trigger()
        t_next += period
        delay = t_next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        else:  # fell behind (a busy machine): do not burst to catch up
            t_next = time.perf_counter()


def _shutdown(cams, trigger_thread) -> list[str]:
    """Stop grabbers, stop acquisition, drain what Aravis holds, let the writers flush and close.

    Every wait is bounded: a thread is waited for as long as it makes progress and reported
    (never waited for for ever) after ``STALL_S`` without any. Returns the problems.
    """
    problems: list[str] = []
    if trigger_thread is not None:
        _join(trigger_thread, lambda: 0, problems, "the software trigger")
    for c in cams:
        if c.grab_thread.ident is not None:
            _join(c.grab_thread, c.progress, problems, f"{c.name}: the grabber")
    for c in cams:
        try:
            c.cam.stop_acquisition()
        except Exception:  # a camera that is gone: what was received is still written
            pass
        if c.armed and not c.grab_thread.is_alive():  # the stream has one consumer at a time
            c.drain()
        c.queue.put(None)
    for c in cams:
        if c.write_thread.ident is None:  # never started: nothing queued, close here
            c.writer.close()
            c.closed = True
        else:
            _join(c.write_thread, c.progress, problems, f"{c.name}: the writer")
            if not c.closed and not c.error:
                problems.append(f"{c.name}: the writer did not finish; the last frames may be missing")
    return problems


def _join(thread: threading.Thread, progress: Callable[[], int], problems: list[str], what: str) -> None:
    """Wait for ``thread`` while ``progress()`` moves; give up after STALL_S without progress."""
    last, t_last = progress(), time.monotonic()
    while True:
        thread.join(timeout=0.2)
        if not thread.is_alive():
            return
        now = progress()
        if now != last:
            last, t_last = now, time.monotonic()
        elif time.monotonic() - t_last > STALL_S:
            problems.append(f"{what} thread made no progress for {STALL_S:.0f} s and was left behind")
            return
