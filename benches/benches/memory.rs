//! Placeholder: criterion benchmark of the memory stage, being written.
fn main() {}
