//! Per-frame nodes on several workers: the node's thread numbers items as they arrive and
//! hands them to whichever worker is free; each worker records what the operator emitted for
//! its item; the node's thread replays the records, and hands each item's prepared result to
//! the in-order part, strictly in arrival order. The outputs are therefore those of one
//! worker, whatever the count and the timing.

use std::collections::BTreeMap;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::Ordering;
use std::thread;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Select, Sender};

use super::{Shared, Timing, count_input, panic_message};
use crate::frame::Frame;
use crate::operator::{BoxError, PerFrameNode, Prepared, Work};
use crate::transport::{EdgeReceiver, Emitter, NodeCounters, Recorded};

/// The most workers a node gets by default, however many cores the machine has: beyond it
/// the in-order replay on the node's thread is the limit.
pub const MAX_DEFAULT_WORKERS: usize = 16;

/// The machine's cores, at most [`MAX_DEFAULT_WORKERS`].
pub fn default_workers() -> usize {
    thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(MAX_DEFAULT_WORKERS)
}

/// Items handed out and not yet replayed, per worker: enough to keep every worker busy while
/// one slow item holds the replay, few enough to bound memory.
const IN_FLIGHT_PER_WORKER: usize = 4;

struct Job {
    number: u64,
    port: usize,
    frame: Frame,
}

/// What a worker made of one item.
struct Done {
    number: u64,
    recorded: Vec<Recorded>,
    result: Result<Prepared, BoxError>,
    busy: Duration,
}

/// A node's edges as its thread holds them.
pub(super) struct NodeIo<'a> {
    pub emitter: &'a mut Emitter,
    pub inputs: &'a [(usize, EdgeReceiver)],
    pub counters: &'a NodeCounters,
}

/// Runs a per-frame node on `workers` workers (at least 2) until every input ended.
pub(super) fn per_frame_loop(
    name: &str,
    node: &mut PerFrameNode,
    workers: usize,
    io: NodeIo,
    shared: &Shared,
    time: &mut Timing,
) -> Result<(), BoxError> {
    let NodeIo {
        emitter,
        inputs,
        counters,
    } = io;
    let limit = workers * IN_FLIGHT_PER_WORKER;
    let (job_tx, job_rx) = crossbeam_channel::bounded::<Job>(limit);
    // Never more results than items in flight, so a worker never waits to hand one back.
    let (done_tx, done_rx) = crossbeam_channel::bounded::<Done>(limit);
    thread::scope(|scope| {
        for i in 0..workers {
            let work = node.work();
            let (jobs, done) = (job_rx.clone(), done_tx.clone());
            let recorder = emitter.recording();
            thread::Builder::new()
                .name(format!("node:{name}#{i}"))
                .spawn_scoped(scope, move || worker(work.as_ref(), &jobs, &done, recorder))?;
        }
        drop((job_rx, done_tx));
        let mut order = InOrder {
            node,
            emitter,
            time,
            next: 0,
            waiting: BTreeMap::new(),
        };
        // Dropping `job_tx` on the way out (error or not) lets the workers end.
        order.run(job_tx, &done_rx, inputs, counters, shared, limit)
    })
}

/// A worker: items until the node's thread stops handing them out.
fn worker(work: &dyn Work, jobs: &Receiver<Job>, done: &Sender<Done>, mut out: Emitter) {
    while let Ok(job) = jobs.recv() {
        let started = Instant::now();
        let result = catch_unwind(AssertUnwindSafe(|| {
            work.prepare(job.port, job.frame, &mut out)
        }))
        .unwrap_or_else(|panic| Err(panic_message(panic.as_ref()).into()));
        let finished = Done {
            number: job.number,
            recorded: out.take_recorded(),
            result,
            busy: started.elapsed(),
        };
        if done.send(finished).is_err() {
            return;
        }
    }
}

/// The node's thread: hands items out, puts results back in order.
struct InOrder<'a> {
    node: &'a mut PerFrameNode,
    emitter: &'a mut Emitter,
    time: &'a mut Timing,
    /// The number of the next item to replay.
    next: u64,
    /// Results that came back before an earlier item's.
    waiting: BTreeMap<u64, Done>,
}

impl InOrder<'_> {
    fn run(
        &mut self,
        jobs: Sender<Job>,
        done: &Receiver<Done>,
        inputs: &[(usize, EdgeReceiver)],
        counters: &NodeCounters,
        shared: &Shared,
        limit: usize,
    ) -> Result<(), BoxError> {
        let mut select = Select::new();
        for (_, input) in inputs {
            select.recv(&input.rx);
        }
        let done_index = select.recv(done);
        let mut open = inputs.len();
        let mut handed_out: u64 = 0;
        loop {
            let in_flight = (handed_out - self.next) as usize;
            if open == 0 || in_flight >= limit {
                if in_flight == 0 {
                    return Ok(());
                }
                let finished = done.recv().map_err(|_| "every worker of the node ended")?;
                self.arrived(finished)?;
                continue;
            }
            let ready = select.select();
            let index = ready.index();
            if index == done_index {
                let finished = ready
                    .recv(done)
                    .map_err(|_| "every worker of the node ended")?;
                self.arrived(finished)?;
                continue;
            }
            let (port, input) = &inputs[index];
            match ready.recv(&input.rx) {
                Ok(frame) => {
                    count_input(counters, &frame);
                    let job = Job {
                        number: handed_out,
                        port: *port,
                        frame,
                    };
                    jobs.send(job)
                        .map_err(|_| "every worker of the node ended")?;
                    handed_out += 1;
                }
                Err(_) => {
                    select.remove(index);
                    open -= 1;
                }
            }
            if shared.failed.load(Ordering::Relaxed) {
                return Ok(());
            }
        }
    }

    /// A result came back: replays it and every waiting one after it, in order.
    fn arrived(&mut self, finished: Done) -> Result<(), BoxError> {
        self.waiting.insert(finished.number, finished);
        while let Some(done) = self.waiting.remove(&self.next) {
            self.next += 1;
            self.time.busy += done.busy;
            let node = &mut *self.node;
            self.time.step(self.emitter, |out| {
                out.replay(done.recorded)?;
                node.take(done.result?, out)
            })?;
        }
        Ok(())
    }
}
