//! Shared code of the performance binaries and benchmarks (the accuracy tools are in
//! `evaluation/`).

pub mod hop;
