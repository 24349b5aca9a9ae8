//! Placeholder: the memory stage is being written.
