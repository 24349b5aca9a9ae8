//! Placeholder: criterion benchmark of the cognition stage, being written.
fn main() {}
