//! The seam between the transport-free episode driver (`driver.rs`) and the stage runtime:
//! the driver's frames and truth published on the stage's outputs. The simulator stage and
//! the test source (`tests/src/bin/cel-test-source.rs`) both use it.

use crate::driver::EpisodeOutput;
use cel_stage::{Output, StageError};
use shared_types::{Frame, Header, Truth};

/// The driver's messages on the stage's outputs.
pub struct Wire<'a> {
    pub frames: &'a Output<Frame>,
    pub truth: &'a Output<Truth>,
}

impl EpisodeOutput for Wire<'_> {
    type Error = StageError;

    fn truth(
        &mut self,
        header: Header,
        write: &mut dyn FnMut(&mut Truth),
    ) -> Result<(), StageError> {
        self.truth.publish(header, None, |t| write(t)).map(|_| ())
    }

    fn frame(
        &mut self,
        header: Header,
        write: &mut dyn FnMut(&mut Frame),
    ) -> Result<(), StageError> {
        let capture_ns = Some(header.capture_ns);
        self.frames
            .publish(header, capture_ns, |f| write(f))
            .map(|_| ())
    }
}
