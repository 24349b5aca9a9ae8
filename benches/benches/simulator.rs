//! Placeholder: criterion benchmark of the simulator stage, being written.
fn main() {}
