//! Named constants of the CEL contract.
//!
//! Values the paper fixes (grid, history, actions) are constants here; everything the paper
//! leaves open (thresholds, step sizes, weights) lives in configuration, not in this crate.

/// The semantic similarity map is `GRID x GRID` blocks (paper, Methods, "Semantic similarity
/// map": M(s_t) in R^{15x15}).
pub const GRID: usize = 15;
/// Number of blocks in one map.
pub const GRID_CELLS: usize = GRID * GRID;
/// The sequential memory holds k + 1 = 5 steps (paper, Results, SCM; "the last five
/// consecutive time steps").
pub const HISTORY: usize = 5;
/// Largest number of ranked peaks carried in m_t = [n, v1, x1, y1, ..., vn, xn, yn].
pub const MAX_PEAKS: usize = 8;
/// Largest number of template images (multi-view, multi-scale) in one `Templates` message.
pub const MAX_TEMPLATES: usize = 8;
/// Largest template side in pixels; a template is at most this many pixels square.
pub const MAX_TEMPLATE_SIDE: usize = 64;
/// Bytes of one template image at the largest size (RGB8).
pub const MAX_TEMPLATE_BYTES: usize = MAX_TEMPLATE_SIDE * MAX_TEMPLATE_SIDE * 3;
/// Largest camera image: 640x480 RGB8.
pub const MAX_FRAME_WIDTH: usize = 640;
/// Largest camera image height.
pub const MAX_FRAME_HEIGHT: usize = 480;
/// Bytes of the largest camera image.
pub const MAX_FRAME_BYTES: usize = MAX_FRAME_WIDTH * MAX_FRAME_HEIGHT * 3;
/// Default camera image: 480x480 RGB8 (the pod's 480p stream, cropped square).
pub const DEFAULT_FRAME_SIDE: usize = 480;
/// Largest number of obstacles in the `world` obstacle map.
pub const MAX_OBSTACLES: usize = 64;
/// Largest number of per-stage stamps in a trace.
pub const MAX_TRACE: usize = 8;
/// Real-time camera rate (the pod's 30 fps).
pub const FRAME_RATE_HZ: f64 = 30.0;
/// One camera period in nanoseconds.
pub const FRAME_PERIOD_NS: u64 = 33_333_333;

/// Number of discrete actions (paper, Results: "a 12-dimensional vector").
pub const NUM_ACTIONS: usize = 12;

/// The 12 discrete flight actions of the paper, in index order.
///
/// Index order is part of the contract: the policy's outputs, the rules' actions and the
/// simulator's kinematics all use it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum FlightAction {
    Up = 0,
    Down = 1,
    Left = 2,
    Right = 3,
    Forward = 4,
    Back = 5,
    UpLeft = 6,
    UpRight = 7,
    DownLeft = 8,
    DownRight = 9,
    RotateLeft = 10,
    RotateRight = 11,
}

impl FlightAction {
    /// Every action in index order.
    pub const ALL: [FlightAction; NUM_ACTIONS] = [
        FlightAction::Up,
        FlightAction::Down,
        FlightAction::Left,
        FlightAction::Right,
        FlightAction::Forward,
        FlightAction::Back,
        FlightAction::UpLeft,
        FlightAction::UpRight,
        FlightAction::DownLeft,
        FlightAction::DownRight,
        FlightAction::RotateLeft,
        FlightAction::RotateRight,
    ];

    /// The action with this index, or `None` outside 0..11.
    pub fn from_index(index: u8) -> Option<Self> {
        Self::ALL.get(index as usize).copied()
    }

    /// Index on the wire.
    pub fn index(self) -> u8 {
        self as u8
    }

    /// The action that undoes this one's move (up and down, left and right, forward and back,
    /// the diagonals across, the two turns).
    pub fn inverse(self) -> Self {
        match self {
            FlightAction::Up => FlightAction::Down,
            FlightAction::Down => FlightAction::Up,
            FlightAction::Left => FlightAction::Right,
            FlightAction::Right => FlightAction::Left,
            FlightAction::Forward => FlightAction::Back,
            FlightAction::Back => FlightAction::Forward,
            FlightAction::UpLeft => FlightAction::DownRight,
            FlightAction::DownRight => FlightAction::UpLeft,
            FlightAction::UpRight => FlightAction::DownLeft,
            FlightAction::DownLeft => FlightAction::UpRight,
            FlightAction::RotateLeft => FlightAction::RotateRight,
            FlightAction::RotateRight => FlightAction::RotateLeft,
        }
    }

    /// Name used in logs, recordings and reports.
    pub fn name(self) -> &'static str {
        match self {
            FlightAction::Up => "up",
            FlightAction::Down => "down",
            FlightAction::Left => "left",
            FlightAction::Right => "right",
            FlightAction::Forward => "forward",
            FlightAction::Back => "back",
            FlightAction::UpLeft => "up-left",
            FlightAction::UpRight => "up-right",
            FlightAction::DownLeft => "down-left",
            FlightAction::DownRight => "down-right",
            FlightAction::RotateLeft => "rotate-left",
            FlightAction::RotateRight => "rotate-right",
        }
    }
}

/// Length of the policy state s_t = [s_o, s_h, p_t, p_h, m_t, m_h] (paper, Results, "The
/// training process of CEL"): the fused map, the five history maps, the pose, five history
/// poses, the current peaks and five history peak sets.
pub const POLICY_STATE_DIM: usize =
    GRID_CELLS + HISTORY * GRID_CELLS + 4 + HISTORY * 4 + PEAK_STATE_DIM + HISTORY * PEAK_STATE_DIM;
/// Length of one flattened m_t = [n, v1, x1, y1, ..., v8, x8, y8].
pub const PEAK_STATE_DIM: usize = 1 + 3 * MAX_PEAKS;

/// The exit codes of a stage process, which the supervisor reads (docs/contract.md): a user's
/// replacement stage uses the same ones.
pub mod exit_code {
    /// Clean stop (SIGTERM, SIGINT, or the work is done).
    pub const OK: i32 = 0;
    /// A runtime failure.
    pub const RUNTIME: i32 = 1;
    /// Bad command line or configuration: restarting cannot help.
    pub const USAGE: i32 = 2;
    /// A service exists with another type or QoS than this stage's contract: restarting
    /// cannot help.
    pub const CONTRACT: i32 = 3;
}
