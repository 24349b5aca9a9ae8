#!/usr/bin/env python3
"""A drop-in perception stage for the CEL pipeline, in Python (iceoryx2 0.10.0 + numpy).

Subscribes `frame` and `templates`, publishes `similarity`: one 15 x 15 colour-similarity map
per frame, with the frame's header plus this stage's trace stamp, and the frame's pose and
camera. The frame is read where it lies in shared memory (numpy views, no copy).

The map ("HS-cosine", a simpler cousin of our SFC, docs/perception.md): a soft-binned
hue/saturation histogram (12 hue x 3 saturation bins + 4 value bins for achromatic pixels,
d = 40, square-rooted) of every quarter-block cell and every block; the templates'
histograms (Gaussian-weighted towards the template's centre) weighted down in the colours
the frame has a lot of (background weighting); a block's value is the best cosine of its
cell and block windows against the best template, 0 below the threshold.

Run by the supervisor:  cel run --stage perception="python3 examples/python-perception/perception.py"
Check it alone:         cel conformance perception -- python3 examples/python-perception/perception.py
"""

import argparse
import ctypes
import json
import os
import shutil
import subprocess
import sys
import time

try:
    import tomllib
except ImportError:  # Python < 3.11
    tomllib = None

import numpy as np

try:
    import iceoryx2 as iox2
except ImportError:
    print("ERROR perception.py: the iceoryx2 module is missing: pip install iceoryx2==0.10.0 numpy",
          file=sys.stderr)
    sys.exit(2)

# Exit codes of the stage contract (docs/contract.md, "Lifecycle").
EXIT_OK, EXIT_RUNTIME, EXIT_USAGE, EXIT_CONTRACT = 0, 1, 2, 3

STAGE_PERCEPTION = 2
STATE_STARTING, STATE_READY, STATE_STOPPING = 0, 1, 2
GRID = 15
GRID_CELLS = GRID * GRID
MAX_TRACE = 8
MAX_FRAME_BYTES = 640 * 480 * 3
MAX_TEMPLATES = 8
MAX_TEMPLATE_BYTES = 64 * 64 * 3
ENCODING_RGB8 = 1
# Event services: what `shared_types::open_event` asks for.
EVENT_MAX_NOTIFIERS, EVENT_MAX_LISTENERS = 16, 8

u8, u32, u64, f32 = ctypes.c_uint8, ctypes.c_uint32, ctypes.c_uint64, ctypes.c_float

# --- The contract's types (shared_types/src/messages.rs, docs/stages.md) -------------------


class TraceStamp(ctypes.Structure):
    _fields_ = [("stage", u32), ("_reserved", u32), ("recv_ns", u64), ("send_ns", u64)]


class Trace(ctypes.Structure):
    _fields_ = [("len", u32), ("overflowed", u32), ("stamps", TraceStamp * MAX_TRACE)]


class Header(ctypes.Structure):
    _fields_ = [("run_id", u64), ("episode", u32), ("flags", u32), ("frame_id", u64),
                ("capture_ns", u64), ("trace", Trace)]


class UavPose(ctypes.Structure):
    _fields_ = [("x", f32), ("y", f32), ("z", f32), ("yaw", f32)]


class CameraIntrinsics(ctypes.Structure):
    _fields_ = [("fx", f32), ("fy", f32), ("cx", f32), ("cy", f32), ("pitch", f32),
                ("_reserved", f32)]


class Frame(ctypes.Structure):
    _fields_ = [("header", Header), ("width", u32), ("height", u32), ("stride", u32),
                ("encoding", u32), ("pose", UavPose), ("camera", CameraIntrinsics),
                ("pixels", u8 * MAX_FRAME_BYTES)]

    @staticmethod
    def type_name():
        return "cel::Frame/v1"


class TemplateImage(ctypes.Structure):
    _fields_ = [("width", u32), ("height", u32), ("scale", f32), ("view_yaw", f32),
                ("pixels", u8 * MAX_TEMPLATE_BYTES)]


class Templates(ctypes.Structure):
    _fields_ = [("header", Header), ("count", u32), ("generation", u32),
                ("images", TemplateImage * MAX_TEMPLATES)]

    @staticmethod
    def type_name():
        return "cel::Templates/v1"


class SimilarityMap(ctypes.Structure):
    _fields_ = [("header", Header), ("pose", UavPose), ("camera", CameraIntrinsics),
                ("values", f32 * GRID_CELLS), ("best_template", u8 * GRID_CELLS),
                ("_pad", u8 * 3), ("guarded_features", u32), ("_reserved", u32)]

    @staticmethod
    def type_name():
        return "cel::SimilarityMap/v1"


class Heartbeat(ctypes.Structure):
    _fields_ = [("header", Header), ("stage", u32), ("pid", u32), ("seq", u64),
                ("time_ns", u64), ("state", u32), ("_pad", u32), ("processed", u64),
                ("skipped", u64), ("errors", u64), ("last_frame_id", u64)]

    @staticmethod
    def type_name():
        return "cel::Heartbeat/v1"


CHECKED_TYPES = [TraceStamp, Trace, Header, UavPose, CameraIntrinsics, Frame, TemplateImage,
                 Templates, SimilarityMap, Heartbeat]
SERVICES = {"frame": Frame, "templates": Templates, "similarity": SimilarityMap,
            "heartbeat": Heartbeat}

# --- Logging in the supervisor's format -------------------------------------------------

LEVELS = {"error": 0, "warn": 1, "info": 2, "debug": 3, "trace": 4}
log_level = LEVELS["info"]


def log(level, msg):
    if LEVELS[level] <= log_level:
        print(f"{level.upper()} perception: {msg}", file=sys.stderr, flush=True)


def fail(code, msg):
    log("error", msg)
    sys.exit(code)


def now_ns():
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


# --- The contract, read from `cel contract --json`, checked against the structs above ----


def find_cel():
    for c in (os.environ.get("CEL_BIN"), shutil.which("cel"),
              os.path.join(os.path.dirname(os.path.abspath(__file__)),
                           "..", "..", "target", "release", "cel")):
        if c and os.path.isfile(c) and os.access(c, os.X_OK):
            return c
    return None


def load_contract(path):
    if path:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    cel = find_cel()
    if cel is None:
        fail(EXIT_USAGE, "cannot find `cel` for `cel contract --json` (set CEL_BIN or --contract)")
    out = subprocess.run([cel, "contract", "--json"], capture_output=True, text=True, check=False)
    if out.returncode != 0:
        fail(EXIT_USAGE, f"`{cel} contract --json` failed: {out.stderr.strip()}")
    return json.loads(out.stdout)


def check_contract(contract):
    """Every struct's size, alignment and field offsets and sizes as the contract says, and
    every service's type name; a drift stops the stage with exit 3 before it opens anything."""
    types = {t["name"]: t for t in contract["types"]}
    problems = []
    for cls in CHECKED_TYPES:
        t = types.get(cls.__name__)
        if t is None:
            problems.append(f"{cls.__name__}: not in the contract")
            continue
        if ctypes.sizeof(cls) != t["size"] or ctypes.alignment(cls) != t["align"]:
            problems.append(f"{cls.__name__}: {ctypes.sizeof(cls)} B align "
                            f"{ctypes.alignment(cls)} here, {t['size']} B align {t['align']} "
                            "in the contract")
        mine = {name: (getattr(cls, name).offset, getattr(cls, name).size)
                for name, _ in cls._fields_}
        for fld in t["fields"]:
            got = mine.get(fld["name"])
            if got != (fld["offset"], fld["size"]):
                problems.append(f"{cls.__name__}.{fld['name']}: offset/size {got} here, "
                                f"({fld['offset']}, {fld['size']}) in the contract")
    services = {s["service"]: s for s in contract["services"]}
    for name, cls in SERVICES.items():
        s = services.get(name)
        if s is None or s["type_name"] != cls.type_name() or s["size"] != ctypes.sizeof(cls):
            problems.append(f"service {name}: type '{cls.type_name()}' "
                            f"({ctypes.sizeof(cls)} B) here, "
                            f"'{s and s['type_name']}' ({s and s['size']} B) in the contract")
    if problems:
        fail(EXIT_CONTRACT, "contract drift: " + "; ".join(problems[:5]))
    return services


# --- iceoryx2 ports ---------------------------------------------------------------------


class Ports:
    def __init__(self, domain, services):
        self.domain = domain
        self.services = services
        cfg = iox2.config.default()
        cfg.global_cfg.prefix = iox2.FileName.new(f"cel_{domain}_")
        self.config = cfg
        self.node = (iox2.NodeBuilder.new().name(iox2.NodeName.new("perception"))
                     .config(cfg).create(iox2.ServiceType.Ipc))

    def full(self, name):
        return f"cel/{self.domain}/{name}"

    def open(self, name):
        """The publish-subscribe service and its event service, with the contract's QoS."""
        cls, q = SERVICES[name], self.services[name]
        sname = iox2.ServiceName.new(self.full(name))
        try:
            ps = (self.node.service_builder(sname).publish_subscribe(cls)
                  .subscriber_max_buffer_size(q["subscriber_max_buffer"])
                  .history_size(q["history"])
                  .max_subscribers(q["max_subscribers"])
                  .max_publishers(q["max_publishers"])
                  .max_nodes(q["max_nodes"])
                  .subscriber_max_borrowed_samples(q["max_borrowed"])
                  .enable_safe_overflow(True)
                  .open_or_create())
        except Exception as e:  # iceoryx2 raises its own error classes
            if "IncompatibleTypes" in repr(e):
                fail(EXIT_CONTRACT, f"service '{self.full(name)}' carries type "
                     f"{self.existing_type(name)} but this process expects "
                     f"'{cls.type_name()}' ({ctypes.sizeof(cls)} bytes)")
            if "DoesNotSupport" in repr(e) or "Exceeds" in repr(e):
                fail(EXIT_CONTRACT, f"service '{self.full(name)}' exists with other QoS than "
                     f"the contract asks for: {e!r}")
            fail(EXIT_RUNTIME, f"cannot open service '{self.full(name)}': {e!r}")
        try:
            ev = (self.node.service_builder(sname).event().max_notifiers(EVENT_MAX_NOTIFIERS)
                  .max_listeners(EVENT_MAX_LISTENERS).max_nodes(q["max_nodes"])
                  .open_or_create())
        except Exception as e:
            fail(EXIT_RUNTIME, f"cannot open event service '{self.full(name)}': {e!r}")
        return ps, ev

    def existing_type(self, name):
        """The type a service was created with, as `cel status` reads it (the Python API does
        not give the static payload type of a service it cannot open)."""
        cel = find_cel()
        if cel:
            out = subprocess.run([cel, "status", "--domain", self.domain, "--json"],
                                 capture_output=True, text=True, check=False)
            try:
                for s in json.loads(out.stdout)["services"]:
                    if s["name"] == self.full(name) and s["payload_type"]:
                        return f"'{s['payload_type']}' ({s['payload_size']} bytes)"
            except (ValueError, KeyError):
                pass
        return "another type"

    def subscriber(self, name, buffer):
        ps, ev = self.open(name)
        return ps.subscriber_builder().buffer_size(buffer).create(), ev.listener_builder().create()

    def publisher(self, name):
        ps, ev = self.open(name)
        return ps.publisher_builder().create(), ev.notifier_builder().create()


def publish(publisher, notifier, cls, write):
    """Loans a sample, zero-fills it, lets `write` fill it in place, sends and notifies."""
    sample = publisher.loan_uninit()
    ctypes.memset(sample.payload_ptr, 0, ctypes.sizeof(cls))
    msg = sample.payload().contents
    write(msg)
    send_ns = now_ns()
    sample.assume_init().send()
    notifier.notify()
    return send_ns


def take_latest(subscriber):
    """The newest sample waiting and the number of older ones released unread."""
    latest, skipped = None, 0
    while True:
        s = subscriber.receive()
        if s is None:
            return latest, skipped
        if latest is not None:
            latest.delete()
            skipped += 1
        latest = s


def drain(listener):
    listener.try_wait()


# --- The similarity map -----------------------------------------------------------------

HUE_BINS, SAT_BINS, VALUE_BINS = 12, 3, 4
BINS = HUE_BINS * SAT_BINS + VALUE_BINS  # 40
ACHROMATIC = 0.15
CELLS = 2 * GRID  # 2 x 2 cells per block


def colour_lut():
    """For each RGB at 5 bits per channel: (first bin, second bin, weight of the first)."""
    q = (np.arange(32, dtype=np.float32) + 0.5) / 32.0
    r, g, b = np.meshgrid(q, q, q, indexing="ij")
    mx = np.maximum(np.maximum(r, g), b)
    mn = np.minimum(np.minimum(r, g), b)
    delta = mx - mn
    sat = np.where(mx > 0, delta / np.maximum(mx, 1e-6), 0.0)
    safe = np.maximum(delta, 1e-6)
    hue = np.where(mx == r, ((g - b) / safe) % 6.0,
                   np.where(mx == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0)) * 60.0
    # Soft hue: split the vote between the two nearest hue centres (30 degrees apart).
    pos = hue / (360.0 / HUE_BINS) - 0.5
    lo = np.floor(pos)
    w_hi = pos - lo
    h0 = lo.astype(np.int64) % HUE_BINS
    h1 = (h0 + 1) % HUE_BINS
    s_bin = np.clip(((sat - ACHROMATIC) / (1.0 - ACHROMATIC) * SAT_BINS).astype(np.int64),
                    0, SAT_BINS - 1)
    achro = (sat < ACHROMATIC) | (mx < ACHROMATIC)
    v_bin = HUE_BINS * SAT_BINS + np.clip((mx * VALUE_BINS).astype(np.int64), 0, VALUE_BINS - 1)
    b0 = np.where(achro, v_bin, s_bin * HUE_BINS + h0)
    b1 = np.where(achro, v_bin, s_bin * HUE_BINS + h1)
    w0 = np.where(achro, 1.0, 1.0 - w_hi).astype(np.float32)
    return b0.reshape(-1), b1.reshape(-1), w0.reshape(-1)


class HsCosine:
    def __init__(self, threshold=0.7, pixel_step=2, background_exponent=0.5,
                 template_sigma=0.15):
        self.threshold = float(threshold)
        self.step = max(1, int(pixel_step))
        self.bg_exp = float(background_exponent)
        self.sigma = float(template_sigma)
        self.b0, self.b1, self.w0 = colour_lut()
        self.w1 = (1.0 - self.w0).astype(np.float32)
        self.templates = None  # (K, BINS) raw histograms
        self.geometry = None

    def _bins(self, rgb):
        """LUT index of each pixel of an (h, w, 3) uint8 view."""
        return ((rgb[..., 0].astype(np.int32) >> 3) << 10) | \
               ((rgb[..., 1].astype(np.int32) >> 3) << 5) | (rgb[..., 2].astype(np.int32) >> 3)

    def set_templates(self, images):
        hists = []
        for rgb in images:
            h, w, _ = rgb.shape
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            g = np.exp(-(((xx + 0.5) / w - 0.5) ** 2 + ((yy + 0.5) / h - 0.5) ** 2)
                       / (2 * self.sigma ** 2)).reshape(-1)
            idx = self._bins(rgb).reshape(-1)
            hist = np.bincount(self.b0[idx], weights=g * self.w0[idx], minlength=BINS) + \
                np.bincount(self.b1[idx], weights=g * self.w1[idx], minlength=BINS)
            if hist.sum() > 0:
                hists.append(hist)
        self.templates = np.array(hists, dtype=np.float64) if hists else None
        return len(hists)

    def _cell_index(self, h, w):
        """The cell (row-major over CELLS x CELLS) of each sampled pixel, cached per size."""
        key = (h, w, self.step)
        if self.geometry is None or self.geometry[0] != key:
            v = np.arange(0, h, self.step)
            u = np.arange(0, w, self.step)
            cr = (v * CELLS) // h
            cc = (u * CELLS) // w
            cell = (cr[:, None] * CELLS + cc[None, :]).reshape(-1)
            self.geometry = (key, cell * BINS)
        return self.geometry[1]

    def compute(self, rgb):
        """(values[225] float32, best_template[225] uint8) of an (h, w, 3) uint8 view."""
        h, w, _ = rgb.shape
        sub = rgb[::self.step, ::self.step]
        idx = self._bins(sub).reshape(-1)
        base = self._cell_index(h, w)
        n = CELLS * CELLS * BINS
        hist = (np.bincount(base + self.b0[idx], weights=self.w0[idx], minlength=n) +
                np.bincount(base + self.b1[idx], weights=self.w1[idx], minlength=n))
        cells = hist.reshape(CELLS, CELLS, BINS)
        blocks = cells.reshape(GRID, 2, GRID, 2, BINS).sum(axis=(1, 3))
        # Background weighting: template bins the frame is full of count less.
        share = blocks.sum(axis=(0, 1))
        share = share / max(share.sum(), 1e-9)
        fair = 1.0 / BINS
        weight = np.where(share > fair, (fair / np.maximum(share, 1e-12)) ** self.bg_exp, 1.0)
        t = np.sqrt(self.templates * weight[None, :])
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
        # Windows: the four cells of each block and the block itself.
        windows = np.concatenate([
            cells.reshape(GRID, 2, GRID, 2, BINS).transpose(0, 2, 1, 3, 4)
            .reshape(GRID, GRID, 4, BINS),
            blocks[:, :, None, :]], axis=2)
        f = np.sqrt(windows)
        f /= np.maximum(np.linalg.norm(f, axis=3, keepdims=True), 1e-12)
        scores = f @ t.T  # (15, 15, 5, K)
        best_window = scores.max(axis=2)  # (15, 15, K)
        best_t = best_window.argmax(axis=2)
        values = best_window.max(axis=2)
        values = np.where(values >= self.threshold, values, 0.0).astype(np.float32)
        return values.reshape(-1), best_t.astype(np.uint8).reshape(-1)


# --- The stage --------------------------------------------------------------------------


def main():
    global log_level
    ap = argparse.ArgumentParser(description="CEL perception stage in Python (HS-cosine map)")
    ap.add_argument("--domain", default=os.environ.get("CEL_DOMAIN", "default"))
    ap.add_argument("--config", help="stage configuration (TOML, written by the supervisor)")
    ap.add_argument("--log-level", default=os.environ.get("CEL_LOG_LEVEL", "info"),
                    choices=sorted(LEVELS))
    ap.add_argument("--heartbeat-ms", type=int, default=100)
    ap.add_argument("--contract", help="`cel contract --json` output (default: run cel)")
    args = ap.parse_args()
    log_level = LEVELS[args.log_level]

    stage_cfg = {}
    if args.config:
        if tomllib is None:
            fail(EXIT_USAGE, "reading --config needs Python 3.11 (tomllib)")
        try:
            with open(args.config, "rb") as f:
                stage_cfg = tomllib.load(f).get("stage", {})
        except (OSError, ValueError) as e:
            fail(EXIT_USAGE, f"{args.config}: {e}")
    known = {"threshold", "pixel_step", "background_exponent", "template_sigma"}
    for k in sorted(set(stage_cfg) - known):
        log("warn", f"[stage] {k} is for our Rust SFC; this stage ignores it")
    try:
        engine = HsCosine(**{k: v for k, v in stage_cfg.items() if k in known})
    except (TypeError, ValueError) as e:
        fail(EXIT_USAGE, f"[stage]: {e}")

    services = check_contract(load_contract(args.contract))
    ports = Ports(args.domain, services)
    hb_pub, hb_notify = ports.publisher("heartbeat")
    counters = {"seq": 0, "processed": 0, "skipped": 0, "errors": 0, "last_frame_id": 0,
                "run_id": 0}

    def heartbeat(state):
        counters["seq"] += 1

        def write(hb):
            hb.header.run_id = counters["run_id"]
            hb.stage = STAGE_PERCEPTION
            hb.pid = os.getpid()
            hb.seq = counters["seq"]
            hb.time_ns = now_ns()
            hb.state = state
            hb.processed = counters["processed"]
            hb.skipped = counters["skipped"]
            hb.errors = counters["errors"]
            hb.last_frame_id = counters["last_frame_id"]
        publish(hb_pub, hb_notify, Heartbeat, write)

    heartbeat(STATE_STARTING)
    frames, frame_listener = ports.subscriber("frame", services["frame"]["subscriber_buffer"])
    tmpls, tmpl_listener = ports.subscriber("templates",
                                            services["templates"]["subscriber_buffer"])
    out_pub, out_notify = ports.publisher("similarity")

    waitset = iox2.WaitSetBuilder.new().create(iox2.ServiceType.Ipc)
    g_frame = waitset.attach_notification(frame_listener)
    g_tmpl = waitset.attach_notification(tmpl_listener)
    g_tick = waitset.attach_interval(iox2.Duration.from_millis(max(1, args.heartbeat_ms)))
    heartbeat(STATE_READY)
    log("info", f"ready in domain '{args.domain}' (HS-cosine, threshold {engine.threshold})")
    generation = None
    said_no_templates = False

    def take_templates():
        nonlocal generation
        s, _ = take_latest(tmpls)
        if s is None:
            return
        t = s.payload().contents
        if t.generation != generation:
            images = []
            for i in range(min(t.count, MAX_TEMPLATES)):
                im = t.images[i]
                if 0 < im.width <= 64 and 0 < im.height <= 64:
                    px = np.frombuffer(im.pixels, dtype=np.uint8)
                    images.append(px[: im.width * im.height * 3]
                                  .reshape(im.height, im.width, 3).copy())
            used = engine.set_templates(images)
            generation = t.generation
            log("info", f"templates generation {generation}: {used} in use, "
                        f"{len(images) - used} left out")
        s.delete()

    def take_frame():
        nonlocal said_no_templates
        s, skipped = take_latest(frames)
        counters["skipped"] += skipped
        if s is None:
            return
        recv_ns = now_ns()
        f = s.payload().contents
        counters["processed"] += 1
        counters["last_frame_id"] = f.header.frame_id
        counters["run_id"] = f.header.run_id
        w, h, stride = f.width, f.height, f.stride
        if (f.encoding != ENCODING_RGB8 or w == 0 or h == 0 or stride < 3 * w
                or stride * h > MAX_FRAME_BYTES):
            counters["errors"] += 1
            log("warn", f"frame {f.header.frame_id} rejected: {w}x{h} stride {stride} "
                        f"encoding {f.encoding}")
            s.delete()
            return
        if engine.templates is None:
            if not said_no_templates:
                log("info", "no templates yet: publishing no similarity map until they arrive")
                said_no_templates = True
            s.delete()
            return
        # The image where it lies in shared memory: a numpy view, no copy.
        px = np.frombuffer(f.pixels, dtype=np.uint8, count=stride * h)
        rgb = px.reshape(h, stride)[:, : w * 3].reshape(h, w, 3)
        values, best = engine.compute(rgb)

        def write(m):
            ctypes.memmove(ctypes.addressof(m.header), ctypes.addressof(f.header),
                           ctypes.sizeof(Header))
            m.pose = f.pose
            m.camera = f.camera
            np.frombuffer(m.values, dtype=np.float32)[:] = values
            np.frombuffer(m.best_template, dtype=np.uint8)[:] = best
            tr = m.header.trace
            send_ns = now_ns()
            if tr.len < MAX_TRACE:
                st = tr.stamps[tr.len]
                st.stage, st.recv_ns, st.send_ns = STAGE_PERCEPTION, recv_ns, send_ns
                tr.len += 1
            else:
                tr.overflowed = 1
        publish(out_pub, out_notify, SimilarityMap, write)
        del rgb, px, f
        s.delete()

    while True:
        ids, result = waitset.wait_and_process()
        if result in (iox2.WaitSetRunResult.TerminationRequest,
                      iox2.WaitSetRunResult.Interrupt):
            break
        for a in ids:
            if a.has_event_from(g_tick):
                heartbeat(STATE_READY)
            elif a.has_event_from(g_tmpl):
                drain(tmpl_listener)
                take_templates()
            elif a.has_event_from(g_frame):
                drain(frame_listener)
                # New templates first, so a frame is never matched against old ones.
                take_templates()
                take_frame()
    heartbeat(STATE_STOPPING)
    log("info", "stopped (SIGTERM)")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
