//! The simulator: the paper's Gazebo stand-in. A rapier3d world generated from a scenario and
//! a seed, a software camera, the target, distractors and vehicles, the UAV with the 12
//! discrete actions, the truth of every frame, and episodes with success, failure, SR and RPL.
//! No transport code here: `main.rs` wires it to iceoryx2.

pub mod agents;
pub mod driver;
pub mod episode;
pub mod image;
pub mod labels;
pub mod looks;
pub mod oracle;
pub mod render;
pub mod rng;
pub mod scenario;
mod scene;
pub mod sim;
pub mod truth;
pub mod world;

pub use scenario::{Scenario, ScenarioError};
pub use sim::{
    Applied, FrameTruth, LabelledPixels, PixelShows, SceneLabel, Simulation, WalkerPart,
};
