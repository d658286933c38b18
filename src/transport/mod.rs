//! Moving frames between nodes: bounded in-process edges with a blocking (offline) or
//! drop-oldest (online) policy, and the [`Emitter`] through which an operator sends.
//!
//! Frames are `Arc`s, so an edge moves a pointer; fan-out clones the pointer per consumer.

pub mod shm;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, SendTimeoutError, Sender, TrySendError};
use serde::{Deserialize, Serialize};

use crate::frame::Frame;

/// What an edge does when its consumer is slower than its producer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EdgePolicy {
    /// Offline: the producer waits (backpressure); nothing is ever dropped.
    Block,
    /// Online: the oldest queued frame is dropped and counted; capacity 1 keeps the latest.
    DropOldest,
}

impl EdgePolicy {
    pub fn name(self) -> &'static str {
        match self {
            EdgePolicy::Block => "block",
            EdgePolicy::DropOldest => "drop-oldest",
        }
    }
}

/// Counters of one edge, shared by its two ends and read by metrics and progress.
#[derive(Debug, Default)]
pub struct EdgeCounters {
    pub delivered: AtomicU64,
    pub dropped: AtomicU64,
}

/// Why a send did not complete.
#[derive(Debug, thiserror::Error)]
pub enum SendError {
    #[error("the run is stopping")]
    Stopping,
    #[error("node `{consumer}` stopped taking input")]
    ConsumerGone { consumer: String },
}

/// The producing end of one edge.
pub struct EdgeSender {
    tx: Sender<Frame>,
    /// For drop-oldest: a handle on the queue to take the oldest frame out of.
    drain: Option<Receiver<Frame>>,
    consumer: String,
    counters: Arc<EdgeCounters>,
}

/// The consuming end of one edge.
pub struct EdgeReceiver {
    pub rx: Receiver<Frame>,
    pub counters: Arc<EdgeCounters>,
}

/// Creates an edge into node `consumer`.
pub fn edge(policy: EdgePolicy, capacity: usize, consumer: &str) -> (EdgeSender, EdgeReceiver) {
    let (tx, rx) = crossbeam_channel::bounded(capacity.max(1));
    let counters = Arc::new(EdgeCounters::default());
    let drain = (policy == EdgePolicy::DropOldest).then(|| rx.clone());
    (
        EdgeSender {
            tx,
            drain,
            consumer: consumer.to_owned(),
            counters: counters.clone(),
        },
        EdgeReceiver { rx, counters },
    )
}

/// How often a blocked send looks at the stop flag.
const STOP_POLL: Duration = Duration::from_millis(20);

impl EdgeSender {
    fn send(&self, mut frame: Frame, failed: &AtomicBool) -> Result<(), SendError> {
        match &self.drain {
            None => loop {
                match self.tx.send_timeout(frame, STOP_POLL) {
                    Ok(()) => break,
                    Err(SendTimeoutError::Timeout(back)) => {
                        if failed.load(Ordering::Relaxed) {
                            return Err(SendError::Stopping);
                        }
                        frame = back;
                    }
                    Err(SendTimeoutError::Disconnected(_)) => return self.gone(failed),
                }
            },
            Some(drain) => loop {
                match self.tx.try_send(frame) {
                    Ok(()) => break,
                    Err(TrySendError::Full(back)) => {
                        // The consumer may take the oldest first; then the retry succeeds.
                        if drain.try_recv().is_ok() {
                            self.counters.dropped.fetch_add(1, Ordering::Relaxed);
                        }
                        frame = back;
                    }
                    Err(TrySendError::Disconnected(_)) => return self.gone(failed),
                }
            },
        }
        self.counters.delivered.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    fn gone(&self, failed: &AtomicBool) -> Result<(), SendError> {
        if failed.load(Ordering::Relaxed) {
            Err(SendError::Stopping)
        } else {
            Err(SendError::ConsumerGone {
                consumer: self.consumer.clone(),
            })
        }
    }
}

/// Per-node counters the emitter keeps, read by metrics and progress while the run goes on.
#[derive(Debug, Default)]
pub struct NodeCounters {
    pub items_in: AtomicU64,
    /// Items received whose pixels or bytes lie in a received shared-memory sample.
    pub items_in_shared_memory: AtomicU64,
    pub items_out: AtomicU64,
    /// Items the operator skipped, by reason, with the first example of each.
    pub skipped: Mutex<BTreeMap<String, Skipped>>,
    /// Items left out by configuration, by reason.
    pub filtered: Mutex<BTreeMap<String, u64>>,
    /// Time the operator reported spending in named parts of its work (e.g. `network`).
    pub timings: Mutex<BTreeMap<String, Duration>>,
    /// With stamping on (`RunOptions::stamp_frames`): when each item was taken and done.
    pub stamps: Mutex<Vec<Stamp>>,
}

/// When one node handled one frame, on the wall clock (nanoseconds since the epoch), so a
/// frame's way through a live graph can be followed stage by stage across processes.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Stamp {
    /// The frame's sequence and stamp (for live frames: the camera's publish time).
    pub sequence: u64,
    pub origin_nanos: u64,
    /// When the node's thread took the item it made this frame of; None for sources.
    pub taken_nanos: Option<u64>,
    /// When the node sent the frame on (a sink: when it finished with it).
    pub done_nanos: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Skipped {
    pub count: u64,
    pub first: String,
}

/// The output side of a node: sends to every consumer of a port and counts what it does.
/// A worker's emitter ([`Emitter::recording`]) records instead, for the node to replay in
/// input order.
pub struct Emitter {
    ports: Vec<Vec<EdgeSender>>,
    /// Per output port: whether anything consumes it (kept apart from `ports` so a
    /// recording emitter answers as its node's would).
    connected: Vec<bool>,
    failed: Arc<AtomicBool>,
    /// The run's Ctrl-C: set while its sources are being ended.
    interrupt: Arc<AtomicBool>,
    counters: Arc<NodeCounters>,
    blocked: Duration,
    record: Option<Vec<Recorded>>,
    /// Stamping: on, and when the item being processed was taken.
    stamping: bool,
    taken_nanos: Option<u64>,
}

/// What a worker's emitter took for one item, in the order the operator did it.
pub enum Recorded {
    Emit(usize, Frame),
    Skip { reason: String, detail: String },
    Filter(String),
    Time(String, Duration),
}

impl Emitter {
    /// `ports[i]` holds the edges leaving output port `i` (empty when nothing consumes it).
    pub fn new(
        ports: Vec<Vec<EdgeSender>>,
        failed: Arc<AtomicBool>,
        counters: Arc<NodeCounters>,
    ) -> Self {
        Emitter {
            connected: ports.iter().map(|edges| !edges.is_empty()).collect(),
            ports,
            failed,
            interrupt: Arc::new(AtomicBool::new(false)),
            counters,
            blocked: Duration::ZERO,
            record: None,
            stamping: false,
            taken_nanos: None,
        }
    }

    /// Whether the run is stopping because a node failed: a node that waits on something
    /// outside the graph (a peer process) gives up.
    pub fn is_stopping(&self) -> bool {
        self.failed.load(Ordering::Relaxed)
    }

    /// This emitter answering to the run's Ctrl-C flag (the runtime hands it every node).
    pub fn interrupted_by(mut self, interrupt: Arc<AtomicBool>) -> Self {
        self.interrupt = interrupt;
        self
    }

    /// Whether the run was interrupted (Ctrl-C) and its sources are ending: what never
    /// arrives now is the stream's end, not a loss.
    pub fn is_interrupted(&self) -> bool {
        self.interrupt.load(Ordering::Relaxed)
    }

    /// Counts `n` frames of output `port` lost before they reached this node (a graph edge's
    /// overwriting shared-memory queue) as drops of every edge of the port, beside the drops
    /// of the edges themselves, so the report has one drop count per edge.
    pub fn count_dropped(&self, port: usize, n: u64) {
        for edge in self.ports.get(port).into_iter().flatten() {
            edge.counters.dropped.fetch_add(n, Ordering::Relaxed);
        }
    }

    /// Stamps every frame this emitter sends (and every item a sink finishes).
    pub fn stamp_frames(&mut self) {
        self.stamping = true;
    }

    /// Whether the node declares any output port (a sink does not).
    pub fn has_outputs(&self) -> bool {
        !self.connected.is_empty()
    }

    /// Whether frames are stamped.
    pub fn is_stamping(&self) -> bool {
        self.stamping
    }

    /// The item being processed was taken now (stamping only).
    pub fn taken_now(&mut self) {
        if self.stamping {
            self.taken_nanos = Some(crate::clock::wall_clock_nanos());
        }
    }

    /// A sink finished with the item of `origin` (stamping only).
    pub fn done_with(&mut self, origin: &crate::frame::FrameOrigin) {
        if self.stamping {
            self.push_stamp(origin.sequence, origin.stamp_nanos);
        }
    }

    fn push_stamp(&self, sequence: u64, origin_nanos: u64) {
        let stamp = Stamp {
            sequence,
            origin_nanos,
            taken_nanos: self.taken_nanos,
            done_nanos: crate::clock::wall_clock_nanos(),
        };
        self.counters
            .stamps
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(stamp);
    }

    /// An emitter for one of this node's workers: it sends and counts nothing, it records,
    /// and answers `is_connected` as this one does.
    pub fn recording(&self) -> Emitter {
        Emitter {
            ports: Vec::new(),
            connected: self.connected.clone(),
            failed: self.failed.clone(),
            interrupt: self.interrupt.clone(),
            counters: Arc::new(NodeCounters::default()),
            blocked: Duration::ZERO,
            record: Some(Vec::new()),
            stamping: false,
            taken_nanos: None,
        }
    }

    /// What a recording emitter took, emptied.
    pub fn take_recorded(&mut self) -> Vec<Recorded> {
        self.record.as_mut().map(std::mem::take).unwrap_or_default()
    }

    /// Does what a worker's emitter recorded, in its order, as if the operator did it here.
    pub fn replay(&mut self, recorded: Vec<Recorded>) -> Result<(), SendError> {
        for r in recorded {
            match r {
                Recorded::Emit(port, frame) => self.emit(port, frame)?,
                Recorded::Skip { reason, detail } => self.skip(&reason, || detail),
                Recorded::Filter(reason) => self.filter(&reason),
                Recorded::Time(part, spent) => self.add_time(&part, spent),
            }
        }
        Ok(())
    }

    /// An emitter with no consumers, for unit tests of operators that only count.
    pub fn detached(outputs: usize) -> Self {
        Emitter::new(
            (0..outputs).map(|_| Vec::new()).collect(),
            Arc::new(AtomicBool::new(false)),
            Arc::new(NodeCounters::default()),
        )
    }

    /// An emitter whose output ports each feed one unbounded queue, for tests of operators;
    /// also returns its counters, to read skips.
    pub fn capture(outputs: usize) -> (Self, Vec<Receiver<Frame>>, Arc<NodeCounters>) {
        let mut ports = Vec::new();
        let mut receivers = Vec::new();
        for _ in 0..outputs {
            let (tx, rx) = edge(EdgePolicy::Block, 1 << 20, "test");
            ports.push(vec![tx]);
            receivers.push(rx.rx);
        }
        let counters = Arc::new(NodeCounters::default());
        (
            Emitter::new(ports, Arc::new(AtomicBool::new(false)), counters.clone()),
            receivers,
            counters,
        )
    }

    /// Sends `frame` on output port `port` to every consumer (a pointer copy each).
    pub fn emit(&mut self, port: usize, frame: Frame) -> Result<(), SendError> {
        if let Some(record) = self.record.as_mut() {
            record.push(Recorded::Emit(port, frame));
            return Ok(());
        }
        let started = Instant::now();
        let origin = self
            .stamping
            .then(|| (frame.origin().sequence, frame.origin().stamp_nanos));
        let result = self.emit_inner(port, frame);
        self.blocked += started.elapsed();
        result?;
        if let Some((sequence, origin_nanos)) = origin {
            self.push_stamp(sequence, origin_nanos);
        }
        self.counters.items_out.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    fn emit_inner(&self, port: usize, frame: Frame) -> Result<(), SendError> {
        let Some(edges) = self.ports.get(port) else {
            // Invariant: operators emit only on ports they declare; a wrong index is a bug.
            panic!("emit on undeclared output port {port}");
        };
        if let Some((last, rest)) = edges.split_last() {
            for edge in rest {
                edge.send(frame.clone(), &self.failed)?;
            }
            last.send(frame, &self.failed)?;
        }
        Ok(())
    }

    /// Whether anything consumes output port `port` (an operator may skip work if not).
    pub fn is_connected(&self, port: usize) -> bool {
        self.connected.get(port).copied().unwrap_or(false)
    }

    /// Counts an item the operator could not use. `reason` groups the count in the report;
    /// `detail` (the first one is kept) says which item and why.
    pub fn skip(&mut self, reason: &str, detail: impl FnOnce() -> String) {
        if let Some(record) = self.record.as_mut() {
            record.push(Recorded::Skip {
                reason: reason.to_owned(),
                detail: detail(),
            });
            return;
        }
        let mut skipped = self
            .counters
            .skipped
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        match skipped.get_mut(reason) {
            Some(entry) => entry.count += 1,
            None => {
                skipped.insert(
                    reason.to_owned(),
                    Skipped {
                        count: 1,
                        first: detail(),
                    },
                );
            }
        }
    }

    /// Counts an item the graph's configuration chose to leave out (a frame with no t+k, a
    /// near-static frame): reported, but not data loss.
    pub fn filter(&mut self, reason: &str) {
        if let Some(record) = self.record.as_mut() {
            record.push(Recorded::Filter(reason.to_owned()));
            return;
        }
        let mut filtered = self
            .counters
            .filtered
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        *filtered.entry(reason.to_owned()).or_insert(0) += 1;
    }

    /// Adds time spent in a named part of the operator's work (say, inside the network), so
    /// the run reports it beside the node's busy time.
    pub fn add_time(&mut self, part: &str, spent: Duration) {
        if let Some(record) = self.record.as_mut() {
            record.push(Recorded::Time(part.to_owned(), spent));
            return;
        }
        let mut timings = self
            .counters
            .timings
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        *timings.entry(part.to_owned()).or_default() += spent;
    }

    /// Time spent waiting on full edges since the last call (backpressure, not work).
    pub fn take_blocked(&mut self) -> Duration {
        std::mem::take(&mut self.blocked)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{FrameOrigin, Image, PixelFormat};

    fn image(sequence: u64) -> Frame {
        Frame::Image(Arc::new(Image {
            origin: FrameOrigin {
                log: "t".into(),
                topic: "t".into(),
                sequence,
                stamp_nanos: 0,
            },
            frame_id: "cam".into(),
            width: 2,
            height: 1,
            format: PixelFormat::Rgb8,
            pixels: bytes::Bytes::from(vec![1, 2, 3, 4, 5, 6]),
            from_recorded: crate::frame::PixelMap::IDENTITY,
            rectified_to: None,
            encoded: None,
        }))
    }

    #[test]
    fn fan_out_hands_every_consumer_the_same_pixel_memory() {
        let (tx_a, rx_a) = edge(EdgePolicy::Block, 4, "a");
        let (tx_b, rx_b) = edge(EdgePolicy::Block, 4, "b");
        let mut emitter = Emitter::new(
            vec![vec![tx_a, tx_b]],
            Arc::new(AtomicBool::new(false)),
            Arc::new(NodeCounters::default()),
        );
        let frame = image(0);
        let original = frame.payload_bytes().unwrap().as_ptr();
        emitter.emit(0, frame).unwrap();
        let a = rx_a.rx.recv().unwrap();
        let b = rx_b.rx.recv().unwrap();
        assert_eq!(a.payload_bytes().unwrap().as_ptr(), original);
        assert_eq!(b.payload_bytes().unwrap().as_ptr(), original);
    }

    #[test]
    fn drop_oldest_keeps_the_latest_and_counts_the_rest() {
        let (tx, rx) = edge(EdgePolicy::DropOldest, 1, "sink");
        let failed = AtomicBool::new(false);
        for i in 0..5 {
            tx.send(image(i), &failed).unwrap();
        }
        assert_eq!(rx.rx.recv().unwrap().origin().sequence, 4);
        assert_eq!(rx.counters.dropped.load(Ordering::Relaxed), 4);
        assert_eq!(rx.counters.delivered.load(Ordering::Relaxed), 5);
    }

    #[test]
    fn a_blocked_send_gives_up_when_the_run_fails() {
        let (tx, _rx) = edge(EdgePolicy::Block, 1, "sink");
        let failed = AtomicBool::new(false);
        tx.send(image(0), &failed).unwrap();
        failed.store(true, Ordering::Relaxed);
        assert!(matches!(
            tx.send(image(1), &failed),
            Err(SendError::Stopping)
        ));
    }
}
