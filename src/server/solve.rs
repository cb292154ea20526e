//! The body of a job, run on the solver thread pool: solve, publishing snapshots as it goes.
//!
//! The observer runs after every shot, so it does almost nothing: when a snapshot is due it copies
//! the solver's state into a fresh [`Snapshot`] and swaps it into a `watch` channel, which never
//! waits for readers. Nothing here knows about HTTP or the store.

use super::job::{Snapshot, SnapshotValues};
use crate::cancel::CancelToken;
use crate::model::Model;
use crate::pipeline::{self, Prepared};
use crate::solver::{Observer, Solver};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::watch;

/// Where snapshots go: the latest one only.
pub type SnapshotSender = watch::Sender<Option<Arc<Snapshot>>>;

struct Publisher<'a> {
    out: &'a SnapshotSender,
    interval: Duration,
    last: Instant,
    version: u64,
    /// The model the shots being watched belong to.
    model: Arc<Model>,
    /// Test fault: panic after the first shot.
    panic: bool,
}

impl Publisher<'_> {
    fn publish(&mut self, solver: &Solver<'_>) {
        self.version += 1;
        self.last = Instant::now();
        let snap = Arc::new(Snapshot {
            model: self.model.clone(),
            values: SnapshotValues {
                version: self.version,
                display: solver.display_radiosity(),
                radiosity: solver.radiosity().to_vec(),
                progress: solver.progress(),
                energy: solver.energy(),
                ambient: solver.ambient(),
                max_row_sum: solver.max_row_sum(),
                stop: None,
            },
        });
        // `send_replace` stores the value even when nobody is subscribed, and only swaps a pointer
        // under the channel's lock.
        self.out.send_replace(Some(snap));
    }
}

impl Observer for Publisher<'_> {
    fn on_start(&mut self, solver: &Solver<'_>) {
        self.publish(solver);
    }

    fn on_shot(&mut self, solver: &Solver<'_>) {
        if self.panic {
            // Only `Faults::panic_next_solve` gets here: a test of how a failing solve is contained.
            panic!("injected fault: the solve panics after shot {}", solver.progress().shots);
        }
        if self.last.elapsed() >= self.interval {
            self.publish(solver);
        }
    }

    fn on_model(&mut self, model: &Arc<Model>) {
        self.model = model.clone();
    }
}

/// Solves `prepared` until a stop condition or `cancel`, publishing a snapshot as each run starts
/// and at most every `interval` after; returns the final snapshot (with its stop reason), which is not sent.
/// `inject_panic` (a test fault) makes it panic after the first shot.
pub fn run(
    prepared: &Prepared,
    cancel: &CancelToken,
    interval: Duration,
    out: &SnapshotSender,
    inject_panic: bool,
) -> Arc<Snapshot> {
    let mut publisher = Publisher {
        out,
        interval,
        last: Instant::now(),
        version: 0,
        model: prepared.model.clone(),
        panic: inject_panic,
    };
    let solved = pipeline::solve(prepared, cancel, &mut publisher);
    let s = solved.solution;
    Arc::new(Snapshot {
        model: solved.model,
        values: SnapshotValues {
            version: publisher.version + 1,
            display: solved.display,
            radiosity: s.radiosity,
            progress: s.progress,
            energy: s.energy,
            ambient: s.ambient,
            max_row_sum: solved.max_row_sum,
            stop: Some(s.stop),
        },
    })
}
