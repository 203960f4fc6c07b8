"""[sim]: every setting of the simulator, one frozen dataclass per subsection, in one place.

Each ``[sim.x]`` table is one class here (its fields carry their bounds and descriptions);
:class:`SimSettings` composes them. This module imports only the config loader, so every
simulator module can take the table it needs, or the whole ``[sim]``, without an import
circle (the comment above each group names the module that reads it). There is no seed here:
seeds come from the caller (an episode's generator), so one configuration serves every
Monte-Carlo run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from swabd.core.config import ConfigError, Sections, load, param, settings_class


# --- photometric.py: the RGB-lit film's shading, the rear end's imprint, the camera ---------
@settings_class(slots=True)
class PhotometricSettings:
    """[sim.renderer.photometric]: the photometric renderer (hal_sim/photometric.py)."""

    film_rim_slope: float = param("slope of the concave film at the sensing rim", min=0, max=2)
    ambient_bgr: tuple[float, float, float] = param(
        "light reaching the film from no strip (B, G, R levels)", min=0.0, max=255.0
    )
    light_azimuths_deg: tuple[float, ...] = param("directions of the light strips in the image")
    light_elevation_deg: float = param(
        "elevation of the strips' light over the film", min=1, max=89
    )
    light_bgr: tuple[tuple[float, float, float], ...] = param(
        "each strip's colour on a film facing it (B, G, R levels)", min=0.0, max=1000.0
    )
    light_falloff_fraction: float = param(
        "brightness gained towards a strip's side of the film", min=0.0, max=0.9
    )
    specular_fraction: float = param("specular highlight relative to the diffuse", min=0, max=2)
    specular_exponent: float = param("sharpness of the highlight (Blinn)", min=1.0, max=500.0)
    indent_depth_fraction: float = param("indentation depth / contact radius", min=0.0, max=2.0)
    edge_width_fraction: float = param("rear end's rounded edge / contact radius", min=0.01, max=1)
    halo_depth_fraction: float = param("halo depth / indentation depth", min=0.0, max=1.0)
    halo_width_fraction: float = param("halo decay length / contact radius", min=0.01, max=5.0)
    rim_height_fraction: float = param(
        "bulge outside the contact / indentation depth", min=0, max=1
    )
    rim_width_fraction: float = param("width of that bulge / contact radius", min=0.01, max=2.0)
    outline_harmonic_max_fraction: float = param(
        "largest departure of the rear end's outline from its ellipse", min=0.0, max=0.3
    )
    tilt_max_fraction: float = param("largest depth change across the contact", min=0.0, max=0.9)
    contact_darkening_fraction: float = param(
        "albedo lost where the film is pressed", min=0.0, max=0.9
    )
    shot_noise_levels2_per_level: float = param(
        "shot-noise variance per grey level of signal", min=0.0, max=10.0
    )
    jpeg_quality: int = param("MJPEG quality of the camera's stream (0: none)", min=0, max=100)
    rolling_shutter_line_s: float = param(
        "time between two rows' exposures (0: global shutter)", min=0.0, max=1e-3
    )

    def validate(self) -> None:
        if len(self.light_azimuths_deg) != len(self.light_bgr) or not self.light_bgr:
            raise ConfigError(
                f"light_azimuths_deg has {len(self.light_azimuths_deg)} strips, light_bgr "
                f"{len(self.light_bgr)}: give each strip one direction and one colour (>= 1)"
            )


# --- renderer.py: the tactile image --------------------------------------------------------
@settings_class(slots=True)
class RendererSettings:
    """[sim.renderer]: appearance of the simulated tactile image."""

    image_width_px: int = param("image width", min=16, max=4096)
    image_height_px: int = param("image height", min=16, max=4096)
    sensing_centre_px: tuple[float, float] = param("sensing-area centre (u, v)")
    sensing_radius_px: float = param("sensing-area radius", min=4.0, max=4096.0)
    sensing_edge_width_px: float = param("softness of the film/housing edge", min=0.1, max=50.0)
    housing_bgr: tuple[float, float, float] = param(
        "colour of the housing outside the sensing area", min=0.0, max=255.0
    )
    film_start_bgr: tuple[float, float, float] = param(
        "film colour at the start of the RGB-strip gradient", min=0.0, max=255.0
    )
    film_end_bgr: tuple[float, float, float] = param(
        "film colour at the end of the RGB-strip gradient", min=0.0, max=255.0
    )
    gradient_angle_deg: float = param("direction of the gradient in the image", min=-360, max=360)
    vignetting_fraction: float = param("brightness lost at the sensing rim", min=0.0, max=0.9)
    noise_std_levels: float = param("per-pixel sensor noise (std, grey levels)", min=0, max=50)
    noise_bank_size: int = param("number of precomputed noisy backgrounds", min=2, max=64)
    drift_gain_amplitude: float = param("lighting gain drift amplitude", min=0.0, max=0.5)
    drift_gain_period_s: float = param("lighting gain drift period", min=0.1, max=1e6)
    drift_offset_amplitude_levels: float = param("lighting offset drift", min=0.0, max=50.0)
    drift_offset_period_s: float = param("lighting offset drift period", min=0.1, max=1e6)
    blob_darkening_fraction: float = param("film darkening inside the blob", min=-1.0, max=0.95)
    blob_ring_darkening_fraction: float = param("extra darkening at the rim", min=-1.0, max=0.95)
    blob_ring_width_px: float = param("rim ring width (capped at 15 % of r)", min=0.1, max=50)
    blob_edge_width_px: float = param("anti-aliasing width of the blob edge", min=0.2, max=10.0)
    model: str = param("the tactile image model", choices=("grey", "photometric"))
    photometric: PhotometricSettings  # the photometric model's film, lights and camera

    def validate(self) -> None:
        cu, cv = self.sensing_centre_px
        if not (0.0 <= cu < self.image_width_px and 0.0 <= cv < self.image_height_px):
            raise ConfigError(
                f"sensing_centre_px = {list(self.sensing_centre_px)}: must lie inside the "
                f"{self.image_width_px}x{self.image_height_px} image"
            )
        darkest = self.blob_darkening_fraction + self.blob_ring_darkening_fraction
        if not -1.0 <= darkest <= 0.95:
            raise ConfigError(
                f"blob_darkening_fraction + blob_ring_darkening_fraction = {darkest}: "
                "must be within [-1, 0.95]"
            )


# --- swab.py: the swab, the gripper's fingers, the film, the sensor's optics ---------------
@settings_class
class SwabSettings:
    """[sim.swab]: the swab's geometry and shaft, and how one swab differs from the next."""

    length_mm: float = param("total length of the swab, rear end to tip", min=50.0, max=300.0)
    rear_lever_mm: float = param("grip point to rear end (on the film), a", min=1.0, max=100.0)
    shaft_bending_stiffness_n_per_mm: float = param(
        "mean tip stiffness of the shaft's own bending, grip to tip (3EI/b^3)", min=1e-3, max=10.0
    )
    shaft_stiffness_cv: float = param(
        "swab to swab: coefficient of variation of that stiffness (log-normal)", min=0.0, max=0.5
    )
    rear_size_cv: float = param(
        "swab to swab: coefficient of variation of the rear end's size (log-normal)",
        min=0.0,
        max=0.3,
    )
    rear_ellipticity_max: float = param(
        "swab to swab: the rear end's patch is 1 - minor/major up to this (uniform)",
        min=0.0,
        max=0.5,
    )
    rear_tilt_max_deg: float = param(
        "swab to swab: the rear face is tilted against the shaft by up to this (uniform)",
        min=0.0,
        max=20.0,
    )

    def validate(self) -> None:
        if self.rear_lever_mm >= self.length_mm / 2.0:
            raise ConfigError(f"rear_lever_mm = {self.rear_lever_mm}: must be < length_mm / 2")

    @property
    def front_lever_m(self) -> float:
        """b: grip point to tip."""
        return (self.length_mm - self.rear_lever_mm) * 1e-3

    @property
    def rear_lever_m(self) -> float:
        return self.rear_lever_mm * 1e-3


@settings_class
class GripperSettings:
    """[sim.gripper]: the two pneumatic fingers holding the swab."""

    reference_pressure_kpa: float = param("pressure of the paper's fit", min=1.0, max=40.0)
    lateral_k1_n_per_mm: float = param("linear term of F(d) at the reference", min=1e-5, max=1.0)
    lateral_k2_n_per_mm2: float = param("quadratic term of F(d) at the reference", min=0, max=1)
    seating_pressure_kpa: float = param("below this the swab is loose", min=0.0, max=30.0)
    axial_shear_stiffness_n_per_mm: float = param(
        "finger-pad shear stiffness along the swab at the reference pressure", min=0.0, max=10.0
    )
    axial_hold_n_per_kpa: float = param(
        "axial holding (friction) force per kPa of gripper pressure", min=0.0, max=1.0
    )
    axial_seating_max_mm: float = param(
        "grip to grip: the rear end seats up to +- this deeper into the film (uniform)", min=0.0
    )
    pivot_scatter_max_mm: float = param(
        "grip to grip: the pads' effective pivot sits up to +- this along the swab (uniform)",
        min=0.0,
        max=10.0,
    )


@settings_class
class FilmSettings:
    """[sim.film]: the sensor film under the swab's rear end."""

    preload_n: float = param("rear-end force on the film with the tip free", min=0.0, max=0.5)
    k1_n_per_mm: float = param("linear indentation stiffness", min=1e-3, max=10.0)
    k2_n_per_mm2: float = param("quadratic (hardening) indentation stiffness", min=0.0, max=10.0)
    contact_radius0_mm: float = param("contact radius extrapolated to zero indentation", min=0.1)
    contact_growth_mm: float = param("c in r^2 = r0^2 + c*delta", min=0.0, max=100.0)
    min_vacuum_kpa: float = param(
        "vacuum needed to hold the film in shape (no usable blob without it)", min=0.0, max=20.0
    )


@settings_class
class SensorOpticsSettings:
    """[sim.sensor_optics]: rear-end position on the film -> blob in the camera image."""

    px_per_mm: float = param("image scale at the film", min=0.5, max=100.0)
    mount_rotation_deg: float = param(
        "camera rotation about the sensor axis (the core calibrates it, never reads it)",
        min=-360.0,
        max=360.0,
    )
    mirror_v: bool = param("flip the image v axis (v points down, tool y up)")
    blob_jitter_px: float = param("per-frame blob centre jitter (std) at factor 1", min=0.0)
    drift_std_px: float = param("stationary std of the slow rest-blob drift at factor 1", min=0)
    drift_time_constant_s: float = param("correlation time of that drift", min=0.1, max=1e6)


# --- throat.py: the tissue -----------------------------------------------------------------
@settings_class
class ThroatSettings:
    """[sim.throat]: nominal tissue geometry and mechanics (patients scale/randomise some)."""

    lip_depth_mm: float = param("depth of the lips + teeth slab", min=1.0, max=30.0)
    opening_half_width_mm: float = param("mouth opening half-width", min=5.0, max=50.0)
    opening_half_height_mm: float = param("mouth opening half-height", min=5.0, max=50.0)
    palate_height_mm: float = param("palate above the axis", min=2.0, max=40.0)
    pillar_length_mm: float = param("length of the pharyngeal side walls", min=1.0, max=60.0)
    tissue_stiffness_n_per_mm: float = param("nominal normal stiffness", min=1e-3, max=10.0)
    tissue_damping_n_s_per_mm: float = param("normal damping", min=0.0, max=1.0)
    stick_stiffness_ratio: float = param(
        "tangential stick stiffness / normal stiffness", min=0.01, max=10.0
    )


# --- patient.py: patient randomisation -----------------------------------------------------
@settings_class
class PatientSettings:
    """[sim.patient]: ranges patients are drawn from (uniform unless noted)."""

    mouth_nominal_world_m: tuple[float, float, float] = param("nominal lips' centre")
    mouth_offset_max_mm: float = param("+- per world axis around nominal", min=0.0, max=100)
    tilt_max_deg: float = param("+- head tilt about throat x and about throat y", min=0, max=30)
    throat_depth_mm: tuple[float, float] = param("posterior wall depth range", min=30)
    wall_half_width_mm: tuple[float, float] = param("pharyngeal wall half-width", min=3)
    tongue_height_mm: tuple[float, float] = param("tongue surface height (< 0)", max=0)
    stiffness_factor: tuple[float, float] = param(
        "tissue stiffness factor range (log-uniform)", min=0.05, max=20.0
    )
    friction_coefficient: tuple[float, float] = param("tip/mucosa friction", min=0)
    swab_offset_max_mm: float = param("+- swab placement in the gripper (tool x, y)", min=0)
    sensor_noise_factor: tuple[float, float] = param("blob jitter scale", min=0)
    sensor_drift_factor: tuple[float, float] = param("blob drift scale", min=0)

    def validate(self) -> None:
        for name in (
            "throat_depth_mm",
            "wall_half_width_mm",
            "tongue_height_mm",
            "stiffness_factor",
            "friction_coefficient",
            "sensor_noise_factor",
            "sensor_drift_factor",
        ):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ConfigError(f"{name} = [{lo}, {hi}]: lower bound above upper bound")


# --- dynamics.py: the arm and the pumps; world.py: the camera's capture instants -----------
@settings_class
class PatientMotionSettings:
    """[sim.patient_motion]: the patient's head moving (hal_sim/patient_motion.py)."""

    sway_amplitude_mm: float = param("head sway amplitude per axis (peak)", min=0, max=20)
    sway_frequency_hz: tuple[float, float] = param("range of the sway's frequencies")
    sway_components: int = param("sinusoids summed per axis", min=0, max=10)
    breathing_amplitude_mm: float = param("breathing motion along the axis (peak)", min=0, max=10)
    breaths_per_min: tuple[float, float] = param("range of the breathing rate")
    swallows_per_min: float = param("swallowing rate", min=0, max=30)
    swallow_depth_mm: float = param("the wall's forward travel in a swallow", min=0, max=20)
    swallow_duration_s: float = param("a swallow's duration", min=0.05, max=5)
    head_events_per_min: float = param("sudden head motions per minute", min=0, max=30)
    head_event_speed_mps: tuple[float, float] = param("range of a head motion's speed")
    head_event_travel_mm: tuple[float, float] = param("range of a head motion's travel")

    def validate(self) -> None:
        for name in ("sway_frequency_hz", "breaths_per_min", "head_event_speed_mps"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi:
                raise ConfigError(f"sim.patient_motion.{name} = [{lo}, {hi}]: need 0 < lo <= hi")
        lo, hi = self.head_event_travel_mm
        if not 0.0 <= lo <= hi:
            raise ConfigError(f"sim.patient_motion.head_event_travel_mm = [{lo}, {hi}]")


@settings_class
class ArmSettings:
    """[sim.arm]: a Cartesian arm with transport delay, first-order lag and limits."""

    home_position_m: tuple[float, float, float] = param("TCP at start (world)")
    home_rotvec_rad: tuple[float, float, float] = param("tool orientation at start (world)")
    command_delay_s: float = param("bus + driver transport delay", min=0.0, max=0.1)
    velocity_time_constant_s: float = param("first-order lag to the command", min=1e-3, max=1)
    max_speed_mps: float = param("Cartesian speed limit", min=1e-3, max=5.0)
    max_accel_mps2: float = param("Cartesian acceleration limit", min=1e-2, max=100.0)
    pose_gain_per_s: float = param("P-law gain of command_pose", min=0.1, max=200.0)
    command_timeout_s: float = param("velocity commands expire after", min=1e-3, max=10.0)
    orientation_time_constant_s: float = param("orientation lag", min=1e-3, max=1.0)
    max_angular_speed_radps: float = param("orientation rate limit", min=1e-3, max=20.0)
    workspace_min_m: tuple[float, float, float] = param("TCP box lower corner (world)")
    workspace_max_m: tuple[float, float, float] = param("TCP box upper corner (world)")
    feedback_rate_hz: float = param("end-pose feedback rate", min=1.0, max=2000.0)
    feedback_latency_s: float = param("feedback delay after capture", min=0.0, max=0.1)
    feedback_position_noise_m: float = param("feedback position noise (std)", min=0.0)
    feedback_velocity_noise_mps: float = param("feedback velocity noise (std)", min=0.0)
    estop_descent_speed_mps: float = param(
        "emulated Piper: the TCP's slow damped descent in a quick emergency stop (0x150 = 0x01)",
        min=0.0,
        max=0.1,
    )
    power_cut_accel_mps2: float = param(
        "emulated Piper: the TCP's downward acceleration with motor power cut", min=0.0, max=9.81
    )
    power_cut_max_speed_mps: float = param(
        "emulated Piper: the TCP's fall speed limit with motor power cut", min=0.0, max=5.0
    )
    status_interval_feedbacks: int = param(
        "emulated Piper: arm status and driver info every this many feedback frames", min=1
    )
    # the simulated Piper controller (hal_sim/piper_controller.py: the stepped simulation and
    # the emulator of sim-serve)
    adapter_latency_s: float = param(
        "simulated Piper: host <-> bus latency of the USB-CAN adapter, each way", min=0.0, max=0.05
    )
    controller_delay_s: float = param(
        "simulated Piper: a complete end-pose target reaches the motion planner after",
        min=0.0,
        max=0.1,
    )

    def validate(self) -> None:
        for i in range(3):
            lo, hi, home = self.workspace_min_m[i], self.workspace_max_m[i], self.home_position_m[i]
            if not lo < hi:
                raise ConfigError(f"workspace_min_m[{i}] = {lo}: must be < workspace_max_m")
            if not lo <= home <= hi:
                raise ConfigError(f"home_position_m[{i}] = {home}: must be inside the workspace")


@settings_class
class PumpSettings:
    """[sim.pumps]: two pneumatic circuits with first-order pressure dynamics."""

    gripper_time_constant_s: float = param("gripper pressure lag", min=1e-3, max=10.0)
    sensor_time_constant_s: float = param("sensor vacuum lag", min=1e-3, max=10.0)
    gripper_ceiling_kpa: float = param("firmware's gripper ceiling", min=1.0, max=100.0)
    sensor_vacuum_limit_kpa: float = param("firmware's deepest vacuum (< 0)", min=-50, max=-0.1)
    command_delay_s: float = param("serial transport delay of a setpoint", min=0.0, max=0.5)
    telemetry_rate_hz: float = param("telemetry rate", min=1.0, max=1000.0)
    telemetry_latency_s: float = param("telemetry delay after capture", min=0.0, max=0.5)
    noise_kpa: float = param("pressure sensor noise (std)", min=0.0, max=5.0)


@settings_class
class CameraSettings:
    """[sim.camera]: the sensor camera's timing (appearance is [sim.renderer])."""

    fps: float = param("frame rate", min=1.0, max=1000.0)
    capture_latency_s: float = param("mid-exposure -> frame at the driver", min=0.0, max=0.2)
    latency_jitter_s: float = param(
        "latency spread above the least (half-normal std)", min=0, max=0.05
    )
    late_fraction: float = param("frames a whole period later still", min=0.0, max=0.5)
    drop_fraction: float = param("frames never delivered", min=0.0, max=0.5)
    exposure_s: float = param("exposure time (motion blur)", min=0.0, max=0.05)
    jitter_s: float = param("capture-instant jitter (std)", min=0.0, max=0.01)


# --- pump_mcu.py: the pump firmware emulator -----------------------------------------------
@settings_class
class PumpMcuSettings:
    """[sim.pump_mcu]: the emulated firmware's watchdog, trip levels and vent valve.

    The setpoint ceilings and the telemetry rate are the firmware's and live in [sim.pumps]
    (shared with the stepped simulator), not here.
    """

    host_timeout_s: float = param("no valid host frame for this long: vent, latch", min=0.01, max=5)
    overpressure_trip_kpa: float = param("measured gripper pressure that trips", min=1, max=300)
    vacuum_trip_kpa: float = param(
        "measured vacuum deeper than this trips (< 0)", min=-300, max=-0.1
    )
    vent_time_constant_s: float = param("vent valve lag (adds to the pump's)", min=1e-3, max=10)
    control_period_s: float = param("firmware loop period: checks, model step", min=1e-4, max=0.05)


# --- pump_firmware.py: the real firmware in simavr, closed through a pneumatic model --------
@settings_class
class PumpFirmwareSettings:
    """[sim.pump_firmware]: the plant the simavr harness (firmware/harness/pumpsim.c) closes
    around the real firmware: per circuit, pump flow against its head, a leak, the vent valve
    (its time constant is [sim.pump_mcu] vent_time_constant_s, the sensor noise [sim.pumps]
    noise_kpa)."""

    gripper_pump_rate_kpa_s: float = param(
        "gripper pump's pressure rise at full duty from 0 kPa", min=1, max=2000
    )
    gripper_stall_kpa: float = param("gripper pump's dead-head pressure", min=1, max=300)
    gripper_leak_time_constant_s: float = param("closed gripper circuit's leak", min=0.1, max=1e4)
    sensor_pump_rate_kpa_s: float = param(
        "vacuum pump's pressure fall at full duty from 0 kPa (magnitude)", min=1, max=2000
    )
    sensor_stall_kpa: float = param("vacuum pump's deepest vacuum (magnitude)", min=1, max=100)
    sensor_leak_time_constant_s: float = param("closed sensor circuit's leak", min=0.1, max=1e4)
    pump_motor_time_constant_s: float = param("pump motor spin-up", min=1e-3, max=1)
    status_period_s: float = param("harness status lines (simulated time)", min=1e-3, max=0.1)


# --- rig.py: the calibration rigs ----------------------------------------------------------
@settings_class
class RigSettings:
    """[sim.rig]: the calibration rig."""

    gripper_kpa: float = param("gripper pressure during calibration", min=1.0, max=40.0)
    gauge_noise_n: float = param("force gauge noise (std)", min=0.0, max=0.1)
    reading_interval_s: float = param("rig time between readings (lighting drifts)", min=0.0)
    loads_per_direction: int = param("gauge rig: loads applied along each direction", min=2)
    swabs: int = param(
        "gauge rig: swabs one run's readings are spread over (each regripped, own zero blob)",
        min=1,
        max=64,
    )
    load_range_n: tuple[float, float] = param("gauge rig: [least, largest] load applied")
    grip_error_max_mm: float = param("grip rig: first grip off-centre by up to +-", min=0.0)
    regrip_gain_error_fraction: float = param(
        "grip rig: a commanded shift is realised x(1 +- this), per rig", min=0.0, max=0.9
    )
    regrip_noise_mm: float = param("grip rig: placement scatter of one regrip (std)", min=0.0)
    lights_warmup_fraction: float = param(
        "sensor bench: image darker by this at switch-on", min=0.0, max=0.9
    )
    lights_warmup_time_constant_s: float = param(
        "sensor bench: time constant of the warm-up", min=1e-3, max=60.0
    )

    def validate(self) -> None:
        lo, hi = self.load_range_n
        if not 0.0 <= lo < hi:
            raise ConfigError(f"load_range_n = [{lo}, {hi}]: need 0 <= least < largest")
        if self.swabs > self.loads_per_direction:
            raise ConfigError(
                f"swabs = {self.swabs}: must be <= loads_per_direction = "
                f"{self.loads_per_direction} (each swab takes loads along every direction)"
            )


# --- locator.py: the simulated mouth detection ---------------------------------------------
@settings_class
class LocatorSettings:
    """[sim.locator]: the landmark detector's error and the detection latency."""

    landmark_shift_std_px: float = param("per patient: the whole mouth, per axis", min=0.0)
    landmark_bias_std_px: float = param("per patient: each landmark, per axis", min=0.0)
    landmark_noise_std_px: float = param("per frame: each landmark, per axis", min=0.0)
    latency_s: float = param("from the last frame to the detection", min=0.0, max=5.0)
    through_sdk: bool = param("frames through pyrealsense2's software_device and the driver")


# --- face.py: the RGB-D view of the face ---------------------------------------------------
@settings_class
class FaceSettings:
    """[sim.face]: the simulated RGB-D view of the patient's face."""

    fps_hz: float = param("RGB-D frame rate", min=1.0, max=120.0)
    lip_margin_mm: float = param("outer lip contour beyond the opening, corners", min=0, max=30)
    lip_thickness_mm: float = param("outer lip contour beyond the opening, top/bottom", min=0)
    head_half_width_mm: float = param("face ellipse half-width", min=40.0, max=150.0)
    head_half_height_mm: float = param("face ellipse half-height", min=60.0, max=200.0)
    head_centre_height_mm: float = param("face ellipse centre above the lips", min=0, max=100)
    cheek_half_width_mm: float = param("render-only side walls behind the teeth", min=5, max=60)
    lip_plane_tilt_std_deg: float = param("lips' plane vs throat axis, per patient", min=0, max=10)
    depth_noise_at_1m_mm: float = param("depth noise std at 1 m (grows with z^2)", min=0, max=50)
    max_view_angle_deg: float = param("surfaces seen more obliquely give no depth", min=45, max=90)
    dropout_fraction: float = param("random invalid depth pixels", min=0.0, max=0.5)
    hole_count: float = param("mean number of depth holes per frame (Poisson)", min=0, max=100)
    hole_radius_px: tuple[float, float] = param("hole radius range", min=0.5, max=200.0)
    background_distance_m: float = param("the wall behind the patient", min=0.5, max=20.0)
    distance_m: tuple[float, float] = param("stand-alone scenes: camera distance", min=0.1)
    view_angle_max_deg: float = param("stand-alone scenes: +- extra view angle", min=0, max=30)
    opening_scale: tuple[float, float] = param("stand-alone scenes: mouth opening", min=0.3)

    def validate(self) -> None:
        for name in ("hole_radius_px", "distance_m", "opening_scale"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ConfigError(f"{name} = [{lo}, {hi}]: lower bound above upper bound")


# --- serve.py: the simulator behind the real drivers, in real time -------------------------
@settings_class
class ServeSettings:
    """[sim.serve]: ``swabd sim-serve``'s real-time world thread, camera stream and /mouth."""

    world_step_s: float = param("the world thread advances the world this often", min=1e-4)
    max_chunk_s: float = param("most world time advanced per hold of the lock", min=1e-4)
    stream_jpeg_quality: int = param("JPEG quality of the MJPEG camera stream", min=1, max=100)
    mouth_max_frames: int = param("/mouth: frames rendered before giving up", min=1)

    def validate(self) -> None:
        if self.max_chunk_s < self.world_step_s:
            raise ConfigError(
                f"max_chunk_s = {self.max_chunk_s}: must be >= world_step_s = "
                f"{self.world_step_s} (a chunk is at least one step)"
            )


# --- the whole [sim] ----------------------------------------------------------------------
@settings_class
class SimSettings:
    """[sim] (nested tables carry no bounds of their own: a plain annotation)."""

    physics_dt_s: float = param("physics substep (contact, arm, pumps)", min=1e-4, max=0.01)
    contact_max_iterations: int = param("Newton iterations per substep, at most", min=1, max=50)
    contact_tolerance_n: float = param("force balance accepted as equilibrium", min=1e-9, max=0.01)
    contact_max_step_m: float = param(
        "largest Newton step of the tip deflection (trust region)", min=1e-5, max=0.05
    )
    renderer: RendererSettings  # tactile image appearance
    swab: SwabSettings  # swab geometry
    gripper: GripperSettings  # pneumatic fingers
    film: FilmSettings  # sensor film mechanics
    sensor_optics: SensorOpticsSettings  # film -> image mapping
    throat: ThroatSettings  # tissue geometry and contact
    patient: PatientSettings  # patient randomisation ranges
    patient_motion: PatientMotionSettings  # the head moving: sway, breathing, events
    arm: ArmSettings  # simulated arm
    pumps: PumpSettings  # simulated pumps
    pump_mcu: PumpMcuSettings  # pump firmware emulator (serial protocol side)
    pump_firmware: PumpFirmwareSettings  # the real firmware in simavr: its pneumatic model
    camera: CameraSettings  # simulated sensor camera timing
    rig: RigSettings  # force-gauge calibration rig
    locator: LocatorSettings  # simulated mouth detection
    face: FaceSettings  # simulated RGB-D view of the face (mouth detection input)
    serve: ServeSettings  # swabd sim-serve: real-time world thread, camera stream, /mouth

    def validate(self) -> None:
        # the shallowest seating must still press the rear end onto the film (else no blob)
        f = self.film
        k1, k2 = f.k1_n_per_mm, f.k2_n_per_mm2
        nominal_mm = 2.0 * f.preload_n / (k1 + (k1 * k1 + 4.0 * k2 * f.preload_n) ** 0.5)
        if self.gripper.axial_seating_max_mm >= nominal_mm:
            raise ConfigError(
                f"sim.gripper.axial_seating_max_mm = {self.gripper.axial_seating_max_mm}: must "
                f"be < the nominal preload indentation {nominal_mm:.4f} mm (sim.film.preload_n "
                f"= {f.preload_n} through the film's law: sim.film.k1_n_per_mm = {k1}, "
                f"sim.film.k2_n_per_mm2 = {k2}), or a shallow seating lifts the rear end off "
                "the film"
            )
        if self.gripper.pivot_scatter_max_mm >= self.swab.rear_lever_mm:
            raise ConfigError(
                f"sim.gripper.pivot_scatter_max_mm = {self.gripper.pivot_scatter_max_mm}: must "
                f"be < sim.swab.rear_lever_mm = {self.swab.rear_lever_mm}"
            )


@dataclass(frozen=True, eq=False)
class SimSections(Sections):
    """A configuration read for its [sim] section alone (``python -m hal_sim.pump_mcu``)."""

    sim: SimSettings


def load_sim(path: str | Path) -> SimSections:
    """[sim] of the config.toml at ``path``. Its other sections are the daemon's and are not
    checked here: the section registry that names them is the app's, above hal_sim (the daemon
    reading the same file rejects a stray section)."""
    return load(path, SimSections, known=None)
