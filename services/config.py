"""The configuration model tree: one TOML file configures every process.

Every section is a strict pydantic model (unknown keys are errors), so a typo
or an impossible value fails at start with a message naming the field, e.g.
``bench.wfs.noise_rms_nm: Input should be greater than or equal to 0``.

This module is a leaf: it imports nothing else from the project, so the bench
simulator, the offline runner and the services can all share it.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from pfc_core.kinds import SELECTABLE_KINDS

__all__ = ["PfcConfig", "ConfigError", "load_config", "load_config_text", "dump_config_toml"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Velocity = tuple[float, float]


# --------------------------------------------------------------------------- system
class SystemConfig(_Strict):
    """What the bench and the fast loop must agree on."""

    grid_size: Annotated[int, Field(ge=8, le=512, description="phase/FFT grid N (subapertures)")] = 36
    pupil_diameter_subap: Annotated[float, Field(gt=0, description="illuminated pupil, subapertures across")] = 36.0
    pupil_shape: Literal["square", "circular"] = "square"
    central_obstruction: Annotated[float, Field(ge=0, lt=1, description="fraction of the pupil diameter")] = 0.0
    delay_frames: Annotated[int, Field(ge=1, le=3, description="frames from measurement to correction (paper: 2)")] = 2
    frame_rate_hz: Annotated[float, Field(gt=0, description="free-running frame rate")] = 1000.0
    reconstructor: Literal["hudgin", "fried", "mod-hud"] = "mod-hud"

    @model_validator(mode="after")
    def _pupil_fits(self) -> "SystemConfig":
        if self.grid_size % 2:
            raise ValueError(f"grid_size must be even, got {self.grid_size}")
        if self.pupil_diameter_subap > self.grid_size:
            raise ValueError(
                f"pupil_diameter_subap={self.pupil_diameter_subap} is larger than grid_size={self.grid_size}"
            )
        if self.pupil_shape == "circular" and self.pupil_diameter_subap > self.grid_size - 2:
            raise ValueError(
                "a circular pupil needs an empty border of one subaperture for slope management: "
                f"pupil_diameter_subap={self.pupil_diameter_subap} > grid_size - 2 = {self.grid_size - 2}"
            )
        return self


# --------------------------------------------------------------------------- bench
class LayerConfig(_Strict):
    """One frozen-flow layer (also used for an a-priori wind in ``controller.lqg.known_wind``)."""

    velocity_subap_per_frame: Annotated[
        Velocity, Field(description="screen velocity toward +x, +y in subapertures/frame (paper: (0.25, 0))")
    ] = (0.25, 0.0)
    power_fraction: Annotated[
        float, Field(gt=0, le=1, description="share of the total phase variance carried by this layer")
    ] = 1.0

    @model_validator(mode="after")
    def _finite_velocity(self) -> "LayerConfig":
        if not all(math.isfinite(v) for v in self.velocity_subap_per_frame):
            raise ValueError(f"velocity_subap_per_frame must be finite, got {self.velocity_subap_per_frame}")
        return self


class AtmosphereConfig(_Strict):
    """Phase plates of the bench (von Kármán, FFT method with subharmonics)."""

    enabled: Annotated[bool, Field(description="false: no turbulence (noise calibration)")] = True
    layers: Annotated[
        list[LayerConfig], Field(min_length=1, description="layers; power fractions must sum to 1")
    ] = Field(default_factory=lambda: [LayerConfig()])
    total_rms_nm: Annotated[
        float,
        Field(ge=0, description="WFS-measured RMS phase (nm) over the pupil, noise-free, plate still, "
                                "averaged over the travel (paper: 180)"),
    ] = 180.0
    outer_scale_subap: Annotated[
        float, Field(gt=0, description="von Kármán outer scale in subapertures (inf: Kolmogorov)")
    ] = 60.0
    inner_scale_subap: Annotated[
        float,
        Field(ge=0, description="inner scale of the plate in subapertures (Tatarskii cut-off; 0: none); "
                                "sets the power above the subapertures' Nyquist frequency"),
    ] = 0.0
    plate_length_subap: Annotated[
        int, Field(ge=8, description="travel before a reset, or period of a wrapping plate, in subapertures "
                                     "(paper: 160)")
    ] = 160
    boundary: Annotated[
        Literal["reset", "wrap"],
        Field(description="reset: the plate jumps back after plate_length (never periodic in the window); "
                          "wrap: periodic plate"),
    ] = "reset"
    static_aberration_rms_nm: Annotated[
        float, Field(ge=0, description="static aberration seen by the WFS, WFS-measured RMS in nm")
    ] = 0.0
    seed: Annotated[int, Field(description="random seed of the plates (same seed, same plates)")] = 1

    @model_validator(mode="after")
    def _fractions(self) -> "AtmosphereConfig":
        total = sum(l.power_fraction for l in self.layers)
        if abs(total - 1.0) > 1e-6:
            raise ValueError(f"layers: power_fraction values must sum to 1, got {total:g}")
        return self


class WfsConfig(_Strict):
    """Shack–Hartmann sensor (geometric, on a fine phase grid)."""

    oversampling: Annotated[int, Field(ge=2, le=16, description="fine phase samples per subaperture")] = 4
    noise_rms_nm: Annotated[
        float, Field(ge=0, description="WFS-measured (FTR-reconstructed) phase noise RMS in nm (paper: 10)")
    ] = 10.0
    seed: Annotated[int, Field(description="random seed of the measurement noise")] = 2


class WooferConfig(_Strict):
    """Low-order, high-stroke mirror with pinned edges."""

    actuators_across: Annotated[int, Field(ge=2, le=16, description="actuators across the pupil (paper: 4)")] = 4
    modes_kept: Annotated[
        int | None, Field(ge=1, description="SVD modes kept by the woofer reconstructor (None: by threshold)")
    ] = None
    leak: Annotated[float, Field(gt=0, le=1, description="woofer integrator leak per frame (paper: 0.99)")] = 0.99
    stroke_nm: Annotated[float, Field(gt=0, description="actuator command limit, +/- nm of phase")] = 2000.0


class TweeterConfig(_Strict):
    """N x N tweeter (binned SLM), actuators on the subaperture corners."""

    leak: Annotated[float, Field(gt=0, le=1, description="tweeter integrator leak per frame (paper: 0.995)")] = 0.995
    stroke_nm: Annotated[float, Field(gt=0, description="actuator command limit, +/- nm of phase")] = 500.0


class TipTiltConfig(_Strict):
    """Tip/tilt mirror: a plane over the pupil (the global tilt a periodic tweeter cannot make)."""

    gain: Annotated[float, Field(ge=0, lt=1, description="tip/tilt integrator gain (two-frame stable below 1)")] = 0.25
    leak: Annotated[float, Field(gt=0, le=1, description="tip/tilt integrator leak per frame")] = 0.99
    stroke_nm: Annotated[float, Field(gt=0, description="limit on each plane slope, +/- nm of phase per subaperture")] = 200.0


class DmConfig(_Strict):
    woofer: WooferConfig = WooferConfig()
    tweeter: TweeterConfig = TweeterConfig()
    tip_tilt: TipTiltConfig = TipTiltConfig()


class CameraConfig(_Strict):
    """Far-field camera (PSF of the residual phase)."""

    wavelength_nm: Annotated[float, Field(gt=0, description="imaging wavelength in nm")] = 570.0
    stack_every_frames: Annotated[int, Field(ge=1, description="one exposure every this many frames (paper: 50)")] = 50
    padding: Annotated[int, Field(ge=2, le=8, description="zero-padding factor of the pupil (samples per lambda/D)")] = 4
    non_common_path_rms_nm: Annotated[
        float, Field(ge=0, description="static aberration seen only by the camera, RMS nm over the pupil")
    ] = 0.0
    seed: Annotated[int, Field(description="random seed of the non-common-path map")] = 3


class VibrationConfig(_Strict):
    """One vibration line of the bench (bench_sim/vibrations.py, docs/VIBRATIONS.md).

    ``target`` is ``"tip"`` (x tilt), ``"tilt"`` (y tilt) or a Fourier mode
    ``[k, l]`` of the scenario's grid (a real cosine pattern of that mode).
    """

    target: Literal["tip", "tilt"] | tuple[int, int]
    frequency_cycles_per_frame: Annotated[
        float, Field(gt=0, lt=0.5, description="line frequency, cycles/frame (0 < f < 1/2)")
    ]
    rms_nm: Annotated[float, Field(ge=0, description="WFS-measured RMS of the vibration over the pupil, nm")]
    linewidth_cycles_per_frame: Annotated[
        float, Field(ge=0, lt=0.1, description="Lorentzian FWHM of the line (0: a pure line), cycles/frame")
    ] = 0.0
    seed: Annotated[int, Field(description="random seed of the line's phase")] = 5

    @model_validator(mode="after")
    def _finite(self) -> "VibrationConfig":
        for name in ("frequency_cycles_per_frame", "rms_nm", "linewidth_cycles_per_frame"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")
        if isinstance(self.target, tuple) and self.target == (0, 0):
            raise ValueError("target [0, 0] is piston, which the WFS cannot see")
        return self


class BenchConfig(_Strict):
    atmosphere: AtmosphereConfig = AtmosphereConfig()
    wfs: WfsConfig = WfsConfig()
    dm: DmConfig = DmConfig()
    camera: CameraConfig = CameraConfig()
    vibrations: list[VibrationConfig] = Field(default_factory=list)
    clock: Annotated[
        Literal["lockstep", "free"],
        Field(description="lockstep: wait for the commands of frame n; free: run at system.frame_rate_hz"),
    ] = "lockstep"


# --------------------------------------------------------------------------- controllers
class IntegratorConfig(_Strict):
    gain: Annotated[float, Field(ge=0, lt=2)] = 0.25
    leak: Annotated[float, Field(gt=0, le=1)] = 0.99


class LqgConfig(_Strict):
    static_alpha: Annotated[float, Field(gt=0, lt=1)] = 0.995
    static_power_fraction: Annotated[float, Field(ge=0, le=1)] = 0.1
    layer_alpha_magnitude: Annotated[float, Field(gt=0, lt=1)] = 0.999
    known_wind: list[LayerConfig] = Field(default_factory=list)


class ControllerConfig(_Strict):
    initial: Literal[SELECTABLE_KINDS] = "integrator"
    integrator: IntegratorConfig = IntegratorConfig()
    lqg: LqgConfig = LqgConfig()


class WindIdConfig(_Strict):
    interval_s: Annotated[float, Field(gt=0)] = 5.0
    frames: Annotated[int, Field(ge=64)] = 2048
    listening: Annotated[
        Literal["bursts", "continuous"],
        Field(description="bursts: subscribe to the POL (and, for an identification that judges, the "
                          "POL slopes) only to collect the next identification's frames, then unsubscribe "
                          "until the next one is due (the publisher then sends them to nobody else but the "
                          "recorder); continuous: always subscribed to both"),
    ] = "bursts"
    segment_length: Annotated[int, Field(ge=16)] = 256
    max_layers: Annotated[int, Field(ge=1, le=5)] = 3
    metric_threshold: Annotated[float, Field(gt=0, le=1)] = 0.7
    velocity_max_subap_per_frame: Annotated[float, Field(gt=0)] = 1.0
    auto_swap: bool = True
    model_vibrations: Annotated[
        bool, Field(description="model identified vibration lines (damped oscillators) in the designed set")
    ] = True
    judge: Annotated[
        bool, Field(description="also train the flow-following slope predictor (kind lmmse) on the loop's POL "
                                "slopes and tilt POL (telemetry/pol_slopes, which the wind ID then subscribes "
                                "to; the POL modes where those are missing), replay integrator, PFC and it on "
                                "held-out recent frames and publish the best (pfc_core.replay.judge). Off unless "
                                "the file sets it (configs/paper.toml does): subscribed, the POL slopes cost the "
                                "frame path ~2 us a frame and the telemetry publisher ~40 us of CPU a frame "
                                "(docs/REPRODUCE.md, in service)")
    ] = False
    judge_margin: Annotated[
        float, Field(ge=0, lt=1, description="relative residual improvement a candidate needs over the kind in force")
    ] = 0.05
    judge_holdout: Annotated[
        float, Field(gt=0, lt=1, description="fraction of the buffer (its most recent frames) the candidates are judged on")
    ] = 0.25
    line_false_alarm: Annotated[
        float, Field(gt=0, lt=1, description="chance of a false tip/tilt vibration line per identification "
                                             "(sets how far above its local continuum a line must stand)")
    ] = 1e-3


# --------------------------------------------------------------------------- transport
class ZenohConfig(_Strict):
    """Endpoints and session settings (services/transport.py turns them into a zenoh.Config).

    Peer mode: the service named ``hub`` listens on ``hub_listen``; every other
    process listens on ``peer_listen`` (ephemeral ports, so peers can also
    reach each other directly after gossip) and connects to ``connect``.
    ``service_listen`` names processes that listen on endpoints of their own
    instead (the fast loop's telemetry publisher, ``fastloop-telemetry``, and
    the services): each listed process dials the ones listed before it, and
    every other process but the hub (``pfc up``'s observer, the dashboard, the
    commands) dials them all, so that no link waits on gossip.
    Client mode (router topology): nobody listens, everybody connects to
    ``connect`` (a router: ``pfc router`` or the eclipse/zenoh container).

    ``auth = "on"`` (the default) secures every session (docs/SECURITY.md):
    services take their identity from ``credentials_dir``, clients from
    ``credentials``; with auth on a client never listens, and ``tcp/``
    endpoints are used as ``tls/`` on the same address.
    """

    loop: Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$")] = "bench"
    mode: Literal["peer", "client"] = "peer"
    hub: Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$", description="service that listens on hub_listen")] = "fastloop"
    hub_listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    peer_listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    service_listen: dict[Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$")], list[str]] = Field(
        default_factory=dict,
        description="peer mode: endpoints each named process listens on instead of peer_listen "
                    "(fastloop-telemetry: the fast loop's telemetry publisher). A listed process dials the "
                    "ones listed before it, every other process but the hub dials them all, so no link "
                    "between them is left to gossip, which tries a link once, and none is opened from gossip "
                    "either (a second link is refused and re-dialled every second) (pfc up takes a free port for "
                    "the publisher and each service it starts; empty: peer_listen, links learnt by gossip)")
    multicast_scouting: bool = False
    command_timeout_s: Annotated[
        float, Field(gt=0, description="lockstep bench: wait for a frame's commands this long, then count and go on")
    ] = 1.0
    auth: Annotated[
        Literal["on", "off"],
        Field(description="on: mutually authenticated TLS links, user/password authentication and the access "
                          "control list of services/security.py on every session; off: open, unauthenticated "
                          "tcp (benches and tests on a trusted machine only)"),
    ] = "on"
    credentials_dir: Annotated[
        str | None,
        Field(description="a credentials set (pfc up / pfc credentials): services run as <dir>/<name>.json "
                          "and listen with <dir>/users.txt"),
    ] = None
    credentials: Annotated[
        str | None,
        Field(description="a client's own identity file (<identity>.json); --credentials and $PFC_CREDENTIALS "
                          "override it"),
    ] = None
    refusals: Annotated[
        Literal["off", "links", "all"],
        Field(description="what a service counts of what Zenoh refuses it (auth on; status 'refused'): links: "
                          "refused links (TLS, user/password) and refused re-dials, free per message; all: also every message its "
                          "access control drops, at a CPU cost on every admitted message (docs/SECURITY.md)"),
    ] = "links"

    @model_validator(mode="after")
    def _hub_listens_on_hub_listen(self):
        if self.hub in self.service_listen:
            raise ValueError(f"zenoh.service_listen: {self.hub!r} is the hub and listens on zenoh.hub_listen; "
                             "remove it from service_listen")
        return self


def _power_of_two(v: int) -> int:
    if v & (v - 1):
        raise ValueError(f"must be a power of two, got {v}")
    return v


class TelemetryConfig(_Strict):
    """What the fast loop publishes (``telemetry/*``, docs/PROTOCOL.md) and how it leaves the loop.

    Every frame goes into a shared-memory ring of ``ring_frames`` frames that a
    separate publisher process empties; ``decimation`` thins the residual,
    commands, timing and state streams, ``pol_decimation`` the POL stream (the
    wind ID needs every POL frame: keep it at 1 where the wind ID runs).
    """

    decimation: Annotated[int, Field(ge=1)] = 1
    pol_decimation: Annotated[int, Field(ge=1)] = 1
    ring_frames: Annotated[
        int, Field(ge=64, le=65536, description="frames the telemetry ring holds (a power of two)"),
        AfterValidator(_power_of_two),
    ] = 2048


class SchedulingConfig(_Strict):
    """CPU scheduling: the frame path first, the slow services last (:mod:`services.scheduling`).

    ``realtime``: the fast loop's thread, Zenoh's I/O threads in the fast loop
    and the bench, and the simulated bench run under ``SCHED_FIFO``, the I/O
    threads at ``io_rt_priority`` and the loop's thread below them at
    ``loop_rt_priority`` (so a frame's arrival and its commands' departure are
    never queued behind the loop's own polling). ``on`` fails at start-up
    where it is not permitted, ``off`` never uses it, ``auto`` uses it with a
    free-running bench when permitted and says so in the log and in
    ``status`` otherwise (lockstep has no deadline to keep).

    ``slow_services``: ``idle`` runs the wind ID, recorder, telemetry
    publisher and viewer at ``SCHED_IDLE``, preempted at once whenever the
    bench or the loop wakes up (on a machine kept busy by other work they may
    not run at all); ``nice``: niceness 10, a fair share below normal tasks.
    ``auto``: ``idle`` with a free-running bench (a real bench always is),
    ``nice`` in lockstep, where nothing has a deadline and the bench waits for
    the loop anyway.

    ``cpus``: ``auto`` keeps each real-time frame-path process, all its
    threads, on a core of its own where at least two are usable: the fast
    loop on ``fastloop_cpu`` (default: the last usable CPU), the simulated
    bench on ``bench_cpu`` (default: the first). Real-time threads left free
    move between cores at nearly every wake-up and start each stage with cold
    caches (:func:`services.scheduling.pin_threads`). ``off``: the kernel
    places every thread.

    ``slow_services_io``: ``normal`` (where permitted) moves the Zenoh threads
    of idle-class slow services to the normal class, still below the whole
    real-time frame path (:func:`services.scheduling.lift_idle_io_threads`).

    ``slow_services_cpus``: ``not_loop`` keeps the wind ID, the recorder, the
    viewer and the fast loop's telemetry publisher off the fast loop's core
    (with ``cpus = "auto"``), so the loop finds its caches as it left them at
    each frame; ``all``: they run on any core, in the time the frame path
    leaves.
    """

    realtime: Literal["auto", "on", "off"] = "auto"
    io_rt_priority: Annotated[int, Field(ge=2, le=99, description="SCHED_FIFO priority of the frame path's I/O threads and the bench")] = 20
    loop_rt_priority: Annotated[int, Field(ge=1, le=98, description="SCHED_FIFO priority of the fast loop's thread (below io_rt_priority)")] = 10
    slow_services: Literal["auto", "idle", "nice"] = "auto"
    telemetry_rt_priority: Annotated[int, Field(ge=1, le=97, description="SCHED_FIFO priority of the fast loop's telemetry publisher when the frame path is real time (below the loop's)")] = 1
    cpus: Literal["auto", "off"] = "auto"
    fastloop_cpu: Annotated[int | None, Field(ge=0, description="CPU the fast loop keeps (default: the last usable one)")] = None
    bench_cpu: Annotated[int | None, Field(ge=0, description="CPU the simulated bench keeps (default: the first usable one)")] = None
    slow_services_cpus: Literal["all", "not_loop"] = "all"
    cpu_wakeup_latency_us: Annotated[
        int | None,
        Field(ge=0, description="while the frame path runs real time, hold Linux's PM QoS request for CPU wake-up "
                                "latency at this many us (/dev/cpu_dma_latency, root only; 0: idle CPUs poll "
                                "instead of halting, as real-time controllers run); none: leave the power "
                                "management alone"),
    ] = 0
    slow_services_io: Annotated[
        Literal["normal", "idle"],
        Field(description="class of the Zenoh I/O threads of the idle-class slow services (wind ID, recorder): "
                          "normal (where permitted) empties their sockets even when they get no CPU, so a "
                          "starved subscriber never blocks the telemetry publisher for the others"),
    ] = "normal"

    @model_validator(mode="after")
    def _loop_below_io(self) -> "SchedulingConfig":
        if self.loop_rt_priority >= self.io_rt_priority:
            raise ValueError(
                f"loop_rt_priority ({self.loop_rt_priority}) must be below io_rt_priority ({self.io_rt_priority}): "
                "the loop's thread would otherwise keep Zenoh's threads from delivering its own frames")
        if self.telemetry_rt_priority >= self.loop_rt_priority - 1:
            raise ValueError(f"telemetry_rt_priority ({self.telemetry_rt_priority}) must be below the loop's control "
                             f"threads ({self.loop_rt_priority - 1}): telemetry must never delay a frame")
        if self.fastloop_cpu is not None and self.fastloop_cpu == self.bench_cpu:
            raise ValueError(f"fastloop_cpu and bench_cpu are both {self.fastloop_cpu}: the fast loop and the bench "
                             "must not share a core (each one's frame path would wait behind the other's)")
        return self

    def resolved(self, clock: str) -> str:
        """``idle`` or ``nice`` for a bench clock."""
        if self.slow_services != "auto":
            return self.slow_services
        return "idle" if clock == "free" else "nice"

    def wants_realtime(self, clock: str) -> bool:
        """Whether the frame path should try ``SCHED_FIFO`` with this bench clock."""
        return self.realtime == "on" or (self.realtime == "auto" and clock == "free")


class FastLoopConfig(_Strict):
    """How the fast-loop process waits for the next slopes.

    ``paced``: sleep until ``spin_margin_us`` before the next slopes are due
    (one frame period after the last, :class:`services.scheduling.ArrivalPacer`),
    then poll across the arrival: a frame is taken within microseconds, with
    the core free the rest of the period. ``spin``: poll all the time (one
    core kept busy). ``nap``: poll with ~100 us naps between polls, for
    lockstep, where frames come when the bench has the commands rather than
    on a clock. ``auto``: ``paced`` with a free-running bench, ``nap`` in
    lockstep.

    Divergence watchdog: for ``divergence_watch_frames`` after a swap, a
    residual RMS above ``divergence_factor`` times its level before the swap
    for ``divergence_frames`` frames puts the previous controller back.
    After lost frames the loop catches up whatever the controller: the next
    ``max(divergence_frames, 2 x frames lost)`` frames are not judged.

    Slopes queue: while the loop is held up (a stall of the machine), up to
    ``slopes_queue_frames`` slopes messages wait; each is then stepped in
    order, so the controller's history has no hole. Frames beyond it are
    evicted, oldest first, and counted as lost.

    Frame trust: a slopes frame older than the last one is stale; one more than
    ``frame_window`` ahead is rejected (so a single bad frame number can neither
    stall nor halt the loop) unless ``resync_frames`` consecutive frames make
    the same jump, which is a real gap (the loop fell behind).
    """

    wait: Literal["auto", "paced", "spin", "nap"] = "auto"
    spin_margin_us: Annotated[
        float, Field(ge=0, le=100_000, allow_inf_nan=False,
                     description="paced wait: start polling this long before the next slopes are due"),
    ] = 100.0
    max_abs_slope_nm: Annotated[
        float, Field(gt=0, allow_inf_nan=False,
                     description="slopes beyond this magnitude (nm/subap) are rejected before the loop sees them"),
    ] = 1.0e4
    slopes_queue_frames: Annotated[
        int, Field(ge=1, le=1024,
                   description="slopes messages kept waiting for the loop; older ones are lost when it overflows "
                               "(256: a 256 ms stall at 1 kHz; a 600 s soak met one of 110 ms)"),
    ] = 256
    frame_window: Annotated[
        int, Field(ge=1, le=1_000_000, description="a frame more than this far ahead of the last one is not trusted"),
    ] = 256
    resync_frames: Annotated[
        int, Field(ge=2, le=1000, description="consecutive frames beyond the window that make a real jump"),
    ] = 3
    divergence_factor: Annotated[
        float, Field(gt=1, le=1000, allow_inf_nan=False,
                     description="after a swap, a residual RMS this many times its pre-swap level is a divergence"),
    ] = 3.0
    divergence_frames: Annotated[
        int, Field(ge=1, le=10_000, description="consecutive frames (none lost between) that make a divergence"),
    ] = 20
    divergence_watch_frames: Annotated[int, Field(ge=1, le=10_000_000, description="frames a swap is watched for")] = 4096
    gain_margin: Annotated[
        float, Field(ge=1, le=10, allow_inf_nan=False,
                     description="an integrator gain/leak is taken only if the loop is still stable at this times the gain"),
    ] = 1.5
    calibration: Annotated[
        str | None,
        Field(description="interaction-model file (`pfc calibrate --out`) the POL slopes use; None: the built-in model"),
    ] = None


class CalibrationConfig(_Strict):
    """The poke plan of ``pfc calibrate`` (docs/CALIBRATION.md): amplitudes, frames, tweeter kernel."""

    woofer_amplitude_nm: Annotated[
        float, Field(ge=0, allow_inf_nan=False, description="woofer actuator poke, nm (0: woofer not poked)")] = 500.0
    tweeter_amplitude_nm: Annotated[
        float, Field(ge=0, allow_inf_nan=False, description="tweeter pixel poke, nm (0: tweeter not poked)")] = 200.0
    tip_tilt_amplitude_nm: Annotated[
        float, Field(ge=0, allow_inf_nan=False, description="tip/tilt plane poke, nm/subap (0: not poked)")] = 50.0
    settle_frames: Annotated[
        int | None, Field(ge=1, le=100, description="frames discarded after each poke (None: delay + 1)")] = None
    average_frames: Annotated[int, Field(ge=1, le=1000, description="frames averaged per block of a poke code")] = 1
    code_spread: Annotated[
        int, Field(ge=2, le=1024, description="Hadamard code order >= this x (modes + 1): a longer plan, "
                                              "a narrower band, less turbulence in the responses")] = 16
    tweeter_radius: Annotated[int, Field(ge=1, le=8, description="half width of the measured tweeter kernel")] = 2
    tweeter_spacing: Annotated[
        int | None, Field(ge=3, le=64, description="pixels between pokes of a tweeter comb (None: 2 radius + 1)")] = None
    timeout_s: Annotated[float, Field(gt=0, le=3600, description="`pfc calibrate` gives up after this long")] = 120.0


class RecorderConfig(_Strict):
    """What the recorder writes and how (sizes per option: docs/RECORDING.md)."""

    streams: Annotated[
        list[str],
        Field(description="telemetry streams, plus 'wfs_slopes' / 'dm_commands' for the raw frame messages"),
    ] = Field(default_factory=lambda: ["residual", "pol", "timing"])
    chunk_frames: Annotated[int, Field(ge=1, le=65536, description="frames per HDF5 chunk and per batched write")] = 256
    precision: Annotated[
        Literal["single", "double"],
        Field(description="single: float32/complex64 arrays; double: float64/complex128"),
    ] = "single"
    compression: Annotated[
        Literal["none", "lzf", "gzip"], Field(description="HDF5 chunk compression filter")
    ] = "none"
    compression_level: Annotated[int, Field(ge=1, le=9, description="gzip level (ignored by lzf/none)")] = 1
    flush_interval_s: Annotated[
        float, Field(gt=0, le=60, description="buffered frames reach the file at least this often (kill -9 loses less)")
    ] = 1.0
    start_timeout_s: Annotated[
        float, Field(gt=0, description="a recording with no telemetry after this long fails (and says so)")
    ] = 120.0
    max_frame_jump: Annotated[
        int, Field(ge=1, description="a frame number further than this from its stream's last one is rejected")
    ] = 1_000_000


class PfcConfig(_Strict):
    """Root of the tree; each service reads its section."""

    system: SystemConfig = SystemConfig()
    bench: BenchConfig = BenchConfig()
    controller: ControllerConfig = ControllerConfig()
    windid: WindIdConfig = WindIdConfig()
    zenoh: ZenohConfig = ZenohConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    fastloop: FastLoopConfig = FastLoopConfig()
    scheduling: SchedulingConfig = SchedulingConfig()
    recorder: RecorderConfig = RecorderConfig()
    calibration: CalibrationConfig = CalibrationConfig()

    @model_validator(mode="after")
    def _vibrations_on_grid(self) -> "PfcConfig":
        h = self.system.grid_size // 2
        for i, v in enumerate(self.bench.vibrations):
            if isinstance(v.target, tuple) and not all(-h <= x <= h for x in v.target):
                raise ValueError(
                    f"bench.vibrations.{i}.target: mode {list(v.target)} is outside the "
                    f"{self.system.grid_size}x{self.system.grid_size} grid (|k|, |l| <= {h})"
                )
        return self


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message names the field."""


def _format(err: ValidationError, source: str) -> str:
    lines = [f"invalid configuration in {source}:"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(root)"
        lines.append(f"  {loc}: {e['msg']}")
    return "\n".join(lines)


def load_config_text(text: str, source: str = "<string>") -> PfcConfig:
    """Parse and validate TOML text; raises :class:`ConfigError`."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source} is not valid TOML: {exc}") from None
    try:
        return PfcConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format(exc, source)) from None


def load_config(path: str | Path | None) -> PfcConfig:
    """Load a TOML scenario file (``None`` gives the defaults)."""
    if path is None:
        return PfcConfig()
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"configuration file not found: {p}")
    return load_config_text(p.read_text(), str(p))


def dump_config_toml(config: "PfcConfig | dict") -> str:
    """TOML text of a configuration (a model or a plain nested dict), readable by :func:`load_config_text`.

    Recorded in every output so that a run can be replayed with exactly its scenario.
    """
    import tomli_w

    data = config.model_dump(mode="json", exclude_none=True) if isinstance(config, BaseModel) else config
    return tomli_w.dumps(data)
