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

/// How many items a long loop handles between two looks at its interrupt check. A look may read
/// the clock (a time limit), so it is not taken for every item.
pub const CHECK_EVERY: usize = 4096;

/// Whether a loop at item `k` (counting from 0) must stop: asks `interrupted` once every
/// [`CHECK_EVERY`] items, at the last of each run of them, so a loop shorter than that never pays
/// for a check. Inlined: the rasteriser's loop over triangles takes it once per triangle.
#[inline]
pub fn due(k: usize, interrupted: Interrupt<'_>) -> bool {
    k % CHECK_EVERY == CHECK_EVERY - 1 && interrupted()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    #[test]
    fn a_token_is_cancelled_once_cancelled_and_in_every_clone() {
        let token = CancelToken::new();
        let clone = token.clone();
        assert!(!token.is_cancelled());
        clone.cancel();
        assert!(token.is_cancelled() && clone.is_cancelled());
    }

    #[test]
    fn a_loop_asks_once_every_check_every_items_at_the_last_of_each_run() {
        let asked = AtomicUsize::new(0);
        let never_fires = || {
            asked.fetch_add(1, Ordering::Relaxed);
            false
        };
        assert!((0..3 * CHECK_EVERY).all(|k| !due(k, &never_fires)));
        assert_eq!(asked.into_inner(), 3, "one look per run of CHECK_EVERY items");
        let stops: Vec<usize> = (0..3 * CHECK_EVERY + 7).filter(|&k| due(k, &|| true)).collect();
        assert_eq!(stops, [CHECK_EVERY - 1, 2 * CHECK_EVERY - 1, 3 * CHECK_EVERY - 1]);
    }
}
