//! Placeholder: criterion benchmark of the perception stage, being written.
fn main() {}
