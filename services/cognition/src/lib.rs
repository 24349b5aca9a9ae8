//! Placeholder: the cognition stage is being written.
