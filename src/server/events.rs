//! Server-Sent Events for one job: `state` events (the whole job) when the state changes and
//! `progress` events when a new snapshot is published.
//!
//! The stream opens with the current state (so a reconnecting client, whatever its
//! `Last-Event-ID`, starts from the truth), follows the job's `watch` channel — which keeps only the
//! latest value, so a slow client skips stale progress instead of queueing it — and ends after the
//! terminal state. It also ends when the server shuts down: an open stream would otherwise hold
//! graceful shutdown forever.

use super::job::JobRecord;
use super::wire::{JobView, ProgressView};
use axum::response::sse::Event;
use futures_util::stream::{self, Stream, StreamExt};
use prometheus_client::metrics::gauge::Gauge;
use serde::Serialize;
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

/// Reconnection delay suggested to clients.
const RETRY: Duration = Duration::from_secs(1);

#[derive(Serialize)]
struct ProgressEvent {
    state: &'static str,
    #[serde(flatten)]
    progress: ProgressView,
}

fn event<T: Serialize>(name: &str, r: &JobRecord, data: &T) -> Event {
    Event::default()
        .event(name)
        .id(r.revision.to_string())
        .json_data(data)
        .unwrap_or_else(|_| Event::default().comment("unencodable event"))
}

fn state_event(r: &JobRecord) -> Event {
    event("state", r, &JobView::of(r))
}

fn progress_event(r: &JobRecord) -> Event {
    event("progress", r, &ProgressEvent { state: r.state.as_str(), progress: ProgressView::of(r) })
}

/// Counts the stream in the `hemirad_sse_clients` gauge while it exists.
struct Open(Gauge);

impl Drop for Open {
    fn drop(&mut self) {
        self.0.dec();
    }
}

struct Follow {
    rx: Option<watch::Receiver<Arc<JobRecord>>>,
    last: Option<Arc<JobRecord>>,
    current: Arc<JobRecord>,
    done: bool,
    _open: Open,
}

/// Events for a job whose record is `current` now; `rx` follows it while it is live.
pub fn follow(
    current: Arc<JobRecord>,
    rx: Option<watch::Receiver<Arc<JobRecord>>>,
    shutdown: CancellationToken,
    clients: Gauge,
) -> impl Stream<Item = Result<Event, Infallible>> {
    clients.inc();
    let start = Follow { rx, last: None, current, done: false, _open: Open(clients) };
    stream::unfold(start, |mut st| async move {
        if st.done {
            return None;
        }
        let Some(last) = st.last.clone() else {
            // First: the state as it is now.
            let now = match &mut st.rx {
                Some(rx) => rx.borrow_and_update().clone(),
                None => st.current.clone(),
            };
            st.done = now.state.is_terminal() || st.rx.is_none();
            st.last = Some(now.clone());
            return Some((vec![state_event(&now).retry(RETRY)], st));
        };
        let rx = st.rx.as_mut()?;
        let now = match rx.changed().await {
            Ok(()) => rx.borrow_and_update().clone(),
            Err(_) => {
                // The job finished and its channel closed; its last value is final.
                st.done = true;
                rx.borrow().clone()
            }
        };
        // A state event carries the progress too, so one change is one event (ids stay unique).
        let events = if now.state != last.state {
            vec![state_event(&now)]
        } else if now.snapshot != last.snapshot || now.progress.shots != last.progress.shots {
            vec![progress_event(&now)]
        } else {
            Vec::new()
        };
        st.done |= now.state.is_terminal();
        st.last = Some(now);
        Some((events, st))
    })
    .flat_map(stream::iter)
    .map(Ok)
    .take_until(shutdown.cancelled_owned())
}
