//! Placeholder: the perception stage is being written.
