//! Every message of the contract.
//!
//! All types are `#[repr(C)]`, fixed size, made only of integers and floats (every bit pattern
//! is a valid value), and start with [`Header`]. Enumerations travel as integers with decoding
//! helpers, so a foreign or corrupt value is a reported error, never undefined behaviour.
//! iceoryx2 checks only type name, size and alignment: bump the `/vN` of a type name whenever a
//! field changes.

use crate::constants::*;
use crate::header::{Header, Trace};
use iceoryx2::prelude::ZeroCopySend;

/// The UAV pose p_t = [x, y, z, theta] (paper, Results): world metres and yaw in radians.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct UavPose {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub yaw: f32,
}

/// Pinhole intrinsics of the gimbal camera and its fixed downward pitch.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct CameraIntrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// Downward pitch of the optical axis below the horizon, radians.
    pub pitch: f32,
    pub _reserved: f32,
}

/// Pixel encodings of a [`Frame`].
pub mod encoding {
    /// 8-bit RGB, row-major, `stride` bytes per row.
    pub const RGB8: u32 = 1;
}

/// One camera image with the pose it was taken from (`cel::Frame/v1`, service `frame`).
#[derive(Debug, ZeroCopySend)]
#[type_name("cel::Frame/v1")]
#[repr(C)]
pub struct Frame {
    pub header: Header,
    pub width: u32,
    pub height: u32,
    /// Bytes per row.
    pub stride: u32,
    /// One of [`encoding`].
    pub encoding: u32,
    pub pose: UavPose,
    pub camera: CameraIntrinsics,
    /// Row-major pixels; only the first `stride * height` bytes are meaningful.
    pub pixels: [u8; MAX_FRAME_BYTES],
}

/// Why a frame's declared geometry cannot be read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameGeometryError {
    #[error("frame declares {width}x{height} with stride {stride}: needs {needed} bytes, the buffer holds {capacity}")]
    ExceedsBuffer {
        width: u32,
        height: u32,
        stride: u32,
        needed: u64,
        capacity: u64,
    },
    #[error("frame stride {stride} is smaller than width {width} x 3")]
    StrideTooSmall { width: u32, stride: u32 },
    #[error("frame encoding {0} is not RGB8 (1)")]
    UnknownEncoding(u32),
    #[error("frame is empty ({width}x{height})")]
    Empty { width: u32, height: u32 },
}

impl Frame {
    /// The meaningful pixel bytes, after checking that the declared size fits the buffer.
    pub fn rgb(&self) -> Result<&[u8], FrameGeometryError> {
        let (w, h, s) = (self.width, self.height, self.stride);
        if self.encoding != encoding::RGB8 {
            return Err(FrameGeometryError::UnknownEncoding(self.encoding));
        }
        if w == 0 || h == 0 {
            return Err(FrameGeometryError::Empty {
                width: w,
                height: h,
            });
        }
        if (s as u64) < (w as u64) * 3 {
            return Err(FrameGeometryError::StrideTooSmall {
                width: w,
                stride: s,
            });
        }
        let needed = (s as u64) * (h as u64);
        if needed > MAX_FRAME_BYTES as u64 {
            return Err(FrameGeometryError::ExceedsBuffer {
                width: w,
                height: h,
                stride: s,
                needed,
                capacity: MAX_FRAME_BYTES as u64,
            });
        }
        Ok(&self.pixels[..needed as usize])
    }
}

/// One template image of the target.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct TemplateImage {
    pub width: u32,
    pub height: u32,
    /// Scale the template was rendered at (metres of ground per pixel).
    pub scale: f32,
    /// Viewing yaw the template was rendered from, radians.
    pub view_yaw: f32,
    /// Row-major RGB8, `width * 3` bytes per row.
    pub pixels: [u8; MAX_TEMPLATE_BYTES],
}

/// Multi-view, multi-scale templates of the target (`cel::Templates/v1`, service `templates`,
/// history 1 so a late or restarted perception gets them at once).
#[derive(Debug, ZeroCopySend)]
#[type_name("cel::Templates/v1")]
#[repr(C)]
pub struct Templates {
    pub header: Header,
    /// Valid entries in `images`.
    pub count: u32,
    /// Incremented whenever the set changes, so a subscriber can tell new from repeated.
    pub generation: u32,
    pub images: [TemplateImage; MAX_TEMPLATES],
}

/// The raw semantic similarity map S_t^raw (`cel::SimilarityMap/v1`, service `similarity`).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("cel::SimilarityMap/v1")]
#[repr(C)]
pub struct SimilarityMap {
    pub header: Header,
    /// Pose and camera of the frame the map was computed from (memory projects with them).
    pub pose: UavPose,
    pub camera: CameraIntrinsics,
    /// Row-major M(s_t): `values[row * GRID + col]`; 0 below the similarity threshold.
    pub values: [f32; GRID_CELLS],
    /// Index of the best-matching template per block.
    pub best_template: [u8; GRID_CELLS],
    pub _pad: [u8; 3],
    /// Features that were NaN, infinite or zero-norm and were kept out of the map.
    pub guarded_features: u32,
    pub _reserved: u32,
}

/// One ranked peak of a map: value and grid position (column, row; block centres at .5).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Peak {
    pub value: f32,
    pub x: f32,
    pub y: f32,
}

/// The observation state m_t = [n, v1, x1, y1, ..., vn, xn, yn] (paper, Results).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct PeakSet {
    /// Valid entries in `peaks`, ranked by value, highest first.
    pub n: u32,
    pub peaks: [Peak; MAX_PEAKS],
}

/// A peak the memory follows across frames, with its cumulative similarity (paper, Fig. 6a).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct TrackedPeak {
    /// Stable id while the peak is followed.
    pub id: u32,
    /// Frames this peak has been followed.
    pub age: u32,
    /// Ground position, world metres.
    pub world_x: f32,
    pub world_y: f32,
    /// Cumulative (fused) similarity.
    pub cumulative: f32,
    /// How far the memory trusts this track to be the target rather than a look-alike, in
    /// [0, 1]: (P / P_max)^kappa, its persistence relative to the most persistent track
    /// (docs/memory.md, step 6). 1 when the memory's dominance term is off.
    pub dominance: f32,
}

/// Where the target was last seen with confidence, in world coordinates.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Landmark {
    /// 1 when a landmark exists in this episode.
    pub valid: u32,
    pub confidence: f32,
    pub x: f32,
    pub y: f32,
    /// UAV pose when the landmark was recorded.
    pub uav: UavPose,
    pub frame_id: u64,
}

/// The sequential memory's output (`cel::FusedState/v2`, service `fused`): S_t, m_t and the
/// history s_h, p_h, m_h of the last `HISTORY` steps.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("cel::FusedState/v2")]
#[repr(C)]
pub struct FusedState {
    pub header: Header,
    pub pose: UavPose,
    pub camera: CameraIntrinsics,
    /// S_t^raw as perception sent it.
    pub raw: [f32; GRID_CELLS],
    /// S_t, the fused map after fake peak elimination.
    pub fused: [f32; GRID_CELLS],
    /// m_t of the fused map.
    pub peaks: PeakSet,
    /// Valid entries in the history arrays, newest first.
    pub history_len: u32,
    /// 1 when the memory runs in passthrough mode (EL(EA)): no fusion, no history.
    pub passthrough: u32,
    /// s_h: raw maps of the last `HISTORY` steps, newest first (entry 0 is the current map).
    pub history_maps: [[f32; GRID_CELLS]; HISTORY],
    /// p_h.
    pub history_poses: [UavPose; HISTORY],
    /// m_h.
    pub history_peaks: [PeakSet; HISTORY],
    /// Valid entries in `tracked`.
    pub n_tracked: u32,
    /// 1 when the history does not reach back to the episode's start: the memory began
    /// mid-episode (it was restarted) or cleared its history after a gap, and the episode's
    /// earlier steps are gone (docs/faults.md). 0 from writers that predate the field, which
    /// is the same as "not restarted".
    pub history_restarted: u32,
    pub tracked: [TrackedPeak; MAX_PEAKS],
    pub landmark: Landmark,
}

/// Operating mode C_t (paper, Results, Fig. 2a): 0 = normal (policy), 1 = anomaly handling.
pub mod mode {
    pub const NORMAL: u8 = 0;
    pub const ANOMALY: u8 = 1;
}

/// Anomaly class recognised by the ACM.
pub mod anomaly {
    pub const NONE: u8 = 0;
    pub const PROLONGED_OCCLUSION: u8 = 1;
    pub const INTENSE_INTERFERENCE: u8 = 2;
}

/// Rule in force (RRM).
pub mod rule {
    pub const NONE: u8 = 0;
    pub const RULE_ONE: u8 = 1;
    pub const RULE_TWO: u8 = 2;
    /// No rule, and no decision the policy may take either: the UAV holds (`mode` = ANOMALY,
    /// `rule_action` = [`super::NO_ACTION`]). Cognition sends it for a state it cannot use (a
    /// non-finite pose) and while the memory rebuilds a history it lost mid-episode (a restart;
    /// docs/faults.md).
    pub const HOLD: u8 = 3;
}

/// Anomaly elimination (AEM) status.
pub mod aem {
    pub const IDLE: u8 = 0;
    pub const HANDLING: u8 = 1;
    pub const RECOVERED: u8 = 2;
    pub const GAVE_UP: u8 = 3;
}

/// Value of an action field that holds no action.
pub const NO_ACTION: u8 = 255;

/// Terms of the categorical objective function (paper, Methods, "The categorical objective
/// function").
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct CofTerms {
    pub j_n: f32,
    pub j_ocl: f32,
    pub j_int: f32,
    pub c_res: f32,
    pub c_t: f32,
    pub c_e: f32,
    pub recovery_reward: f32,
    pub _reserved: f32,
}

/// The cognition stage's output (`cel::Decision/v1`, service `decision`).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("cel::Decision/v1")]
#[repr(C)]
pub struct Decision {
    pub header: Header,
    pub pose: UavPose,
    /// One of [`mode`].
    pub mode: u8,
    /// One of [`anomaly`].
    pub anomaly: u8,
    /// One of [`rule`].
    pub rule: u8,
    /// One of [`aem`].
    pub aem: u8,
    /// Action the rule in force asks for, or [`NO_ACTION`].
    pub rule_action: u8,
    pub _pad: [u8; 3],
    pub cof: CofTerms,
    /// Valid entries of `policy_state`.
    pub policy_state_len: u32,
    pub _pad2: u32,
    /// s_t = [s_o, s_h, p_t, p_h, m_t, m_h], flattened as `POLICY_STATE_DIM` floats.
    pub policy_state: [f32; POLICY_STATE_DIM],
}

/// Who chose an action.
pub mod action_source {
    pub const POLICY: u8 = 0;
    pub const RULE_ONE: u8 = 1;
    pub const RULE_TWO: u8 = 2;
    /// No decision was possible; the UAV holds.
    pub const HOLD: u8 = 3;
}

/// The action for frame `header.frame_id` (`cel::Action/v1`, service `action`).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("cel::Action/v1")]
#[repr(C)]
pub struct Action {
    pub header: Header,
    /// Index into [`crate::FlightAction::ALL`], or [`NO_ACTION`] to hold.
    pub action: u8,
    /// One of [`action_source`].
    pub source: u8,
    pub _pad: [u8; 2],
    /// The network's value of the chosen action, when the policy chose it.
    pub q_value: f32,
}

/// Episode status in [`Truth`].
pub mod episode_status {
    pub const RUNNING: u32 = 0;
    pub const SUCCESS: u32 = 1;
    pub const FAILED_STEP_LIMIT: u32 = 2;
    pub const FAILED_OUT_OF_BOUNDS: u32 = 3;
    pub const FAILED_TARGET_LOST: u32 = 4;
    /// The episode was stopped from outside (supervisor).
    pub const ABORTED: u32 = 5;

    /// Report name of a status.
    pub fn name(status: u32) -> &'static str {
        match status {
            RUNNING => "running",
            SUCCESS => "success",
            FAILED_STEP_LIMIT => "failed: step limit",
            FAILED_OUT_OF_BOUNDS => "failed: out of bounds",
            FAILED_TARGET_LOST => "failed: target lost",
            ABORTED => "aborted",
            _ => "unknown",
        }
    }
}

/// What happened to the action for an earlier frame.
pub mod action_outcome {
    /// No action arrived in time: the UAV held and a deadline miss was counted.
    pub const MISSED: u8 = 0;
    pub const APPLIED: u8 = 1;
    /// The action was invalid (index out of range) or not for the latest frame.
    pub const REJECTED: u8 = 2;
    /// No outcome yet (first frame of an episode).
    pub const NONE: u8 = 3;
}

/// The outcome of the action for frame `frame_id`, with the trace it brought back.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct ActionOutcome {
    pub frame_id: u64,
    /// CLOCK_MONOTONIC ns when the simulator took the action.
    pub received_ns: u64,
    /// Capture time of the frame the action answers.
    pub capture_ns: u64,
    /// One of [`action_outcome`].
    pub outcome: u8,
    pub action: u8,
    pub source: u8,
    pub _pad: [u8; 5],
    pub trace: Trace,
}

/// Ground truth for frame `header.frame_id` (`cel::Truth/v2`, service `truth`). For the
/// supervisor, recorder, evaluator and training only: no stage steers by it in evaluation.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("cel::Truth/v2")]
#[repr(C)]
pub struct Truth {
    pub header: Header,
    pub uav: UavPose,
    pub target_x: f32,
    pub target_y: f32,
    pub target_z: f32,
    pub target_heading: f32,
    /// Share of the target's sample points with a clear line of sight, 0..1.
    pub visible_fraction: f32,
    /// 1 when the target projects inside the image.
    pub in_image: u32,
    pub image_u: f32,
    pub image_v: f32,
    /// Block of the target's centre, or -1.
    pub block_x: i32,
    pub block_y: i32,
    /// Obstacle id that occludes the target, or -1.
    pub occluder_id: i32,
    pub distractors_in_view: u32,
    /// Reward terms of the paper: tracking, loss, boundary (r_m is the policy's own).
    pub r_g: f32,
    pub r_l: f32,
    pub r_b: f32,
    /// One of [`episode_status`].
    pub episode_status: u32,
    pub step: u32,
    /// UAV path length so far, metres.
    pub path_length: f32,
    /// Straight-line distance from the UAV's start to the route's end, metres.
    pub straight_line: f32,
    /// Anomaly in force by truth: one of [`anomaly`].
    pub anomaly_truth: u32,
    /// Deadline misses and rejected actions so far in this episode.
    pub deadline_misses: u32,
    pub rejected_actions: u32,
    /// What happened to the previous frame's action.
    pub last_action: ActionOutcome,
    /// The truth-steered reference controller's action for this frame (it sees the target
    /// through occluders), or [`NO_ACTION`] (always, unless the simulator's `reference_actions`
    /// is on, as `cel train` sets it). Training reads it for guided exploration and the
    /// demonstration margin (docs/policy.md); no evaluated stage may use it.
    pub reference_action: u32,
    /// 1 when the target counts as tracked in this frame (visible enough and near the image
    /// centre: the episode's success test, docs/scenarios.md).
    pub tracking: u32,
}

/// Obstacle kinds in the `world` map.
pub mod obstacle_kind {
    pub const BUILDING: u32 = 1;
    pub const TREE: u32 = 2;
    pub const UMBRELLA: u32 = 3;
    pub const VEHICLE: u32 = 4;
}

/// An occluder as Rule 1 sees it: centre and radius of its boundary, and its height.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Obstacle {
    pub id: u32,
    /// One of [`obstacle_kind`].
    pub kind: u32,
    pub cx: f32,
    pub cy: f32,
    pub radius: f32,
    pub height: f32,
}

/// The flight area.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Bounds {
    pub x_min: f32,
    pub x_max: f32,
    pub y_min: f32,
    pub y_max: f32,
    pub z_min: f32,
    pub z_max: f32,
}

/// The obstacle map (`cel::WorldMap/v2`, service `world`, history 1): the LiDAR / prior-map
/// stand-in Rule 1 needs, and the world's settings that other stages must not guess: the step
/// sizes of the actions the simulator applies (v2; DESIGN.md, "a setting that more than one
/// process needs travels in a message from its owner").
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("cel::WorldMap/v2")]
#[repr(C)]
pub struct WorldMap {
    pub header: Header,
    pub bounds: Bounds,
    /// The step sizes in force: how far one action moves the UAV in this world.
    pub steps: crate::geometry::ActionSteps,
    /// Camera frames per second: what turns a budget in seconds into frames.
    pub frame_rate_hz: f32,
    pub n_obstacles: u32,
    pub _pad: u32,
    pub obstacles: [Obstacle; MAX_OBSTACLES],
}

/// Lifecycle state in a [`Heartbeat`].
pub mod stage_state {
    pub const STARTING: u32 = 0;
    pub const READY: u32 = 1;
    pub const STOPPING: u32 = 2;
}

/// Liveness and counters of one stage (`cel::Heartbeat/v1`, service `heartbeat`).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("cel::Heartbeat/v1")]
#[repr(C)]
pub struct Heartbeat {
    pub header: Header,
    /// `StageId` as `u32`.
    pub stage: u32,
    pub pid: u32,
    pub seq: u64,
    pub time_ns: u64,
    /// One of [`stage_state`].
    pub state: u32,
    pub _pad: u32,
    /// Inputs processed, inputs skipped (latest wins), errors, last frame id handled.
    pub processed: u64,
    pub skipped: u64,
    pub errors: u64,
    pub last_frame_id: u64,
}

/// Commands in [`Control`].
pub mod command {
    /// Start episode `episode` with `seed`, at most `max_steps` steps.
    pub const START_EPISODE: u32 = 1;
    /// Stop the episode in progress (it ends as aborted).
    pub const STOP_EPISODE: u32 = 2;
}

/// Time modes of a run (DESIGN.md, Time).
pub mod time_mode {
    pub const REALTIME: u32 = 1;
    pub const LOCKSTEP: u32 = 2;
}

/// Supervisor commands (`cel::Control/v1`, service `control`).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("cel::Control/v1")]
#[repr(C)]
pub struct Control {
    pub header: Header,
    /// One of [`command`].
    pub command: u32,
    /// One of [`time_mode`].
    pub time_mode: u32,
    pub seed: u64,
    pub max_steps: u32,
    /// Lockstep: how long the simulator waits for an action before counting a miss, ms.
    pub lockstep_timeout_ms: u32,
}

macro_rules! size_check {
    ($($t:ty => $size:expr),* $(,)?) => {
        $(const _: () = assert!(core::mem::size_of::<$t>() == $size, concat!("size of ", stringify!($t), " changed: bump its type name version and this assertion"));)*
    };
}

// Compile-time size assertions: a change of layout must be deliberate (and versioned).
size_check! {
    crate::header::TraceStamp => 24,
    Trace => 8 + 24 * MAX_TRACE,
    Header => 32 + 8 + 24 * MAX_TRACE,
    Frame => 232 + 16 + 16 + 24 + MAX_FRAME_BYTES,
    Templates => 232 + 8 + MAX_TEMPLATES * (16 + MAX_TEMPLATE_BYTES),
    SimilarityMap => 232 + 16 + 24 + 4 * GRID_CELLS + GRID_CELLS + 3 + 8,
    Action => 232 + 8,
    Heartbeat => 232 + 8 + 8 + 8 + 8 + 32,
    Control => 232 + 24,
}
