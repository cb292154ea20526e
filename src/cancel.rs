//! Stopping long work early: a cancellation flag a caller sets, and the polled interrupt check that
//! every long loop (import, meshing, the acceleration stage, each form-factor row, the solve)
//! takes, so that a cancelled job or an expired time limit takes effect within a fraction of a
//! second in every phase.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// A cheap, cloneable cancellation flag (an atomic).
#[derive(Clone, Debug, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    pub fn new() -> Self {
        CancelToken::default()
    }
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// Work stopped early because its interrupt check said so (cancellation or a time limit).
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("interrupted")]
pub struct Interrupted;

/// The check long loops poll (every few thousand items): `true` means stop now. Shared by the
/// threads of a parallel loop, so it must be `Sync`.
pub type Interrupt<'a> = &'a (dyn Fn() -> bool + Sync);

/// An interrupt check that never fires.
pub fn never() -> bool {
    false
}
