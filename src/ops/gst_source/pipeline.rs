//! The GStreamer side of `gst-source` (the `gstreamer` feature): the pipeline parsed and its
//! appsink found, played, and its samples made frames.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;

use super::frames::{
    ACCEPTED_CAPS, RawLayout, RawSizeMismatch, SampleKind, UnsupportedCaps, clock_offset,
    raw_layout, repack, sample_kind, wall_from_clock,
};
use super::{GstSourceConfig, SUPERSEDED};
use crate::clock::wall_clock_nanos;
use crate::frame::{CompressedImage, Frame, FrameOrigin, HoldReason, Image, PixelMap};
use crate::operator::{BoxError, Built, Mode, NodeContext, Produced, Running, Source};
use crate::transport::Emitter;

const RAW: usize = 0;
const COMPRESSED: usize = 1;
const HOLDS: usize = 2;
/// How long one wait for a frame lasts before the bus and the idle limit are looked at.
const POLL: Duration = Duration::from_millis(20);
/// Frames an offline appsink queues before it makes the pipeline wait (backpressure).
const OFFLINE_QUEUE: u32 = 4;

/// Errors of `gst-source`, each naming the pipeline element at fault where there is one.
#[derive(Debug, thiserror::Error)]
pub enum GstSourceError {
    #[error(
        "GStreamer did not initialise: {detail} (install the GStreamer libraries and plugins, see docs/building.md)"
    )]
    Init { detail: String },
    #[error("pipeline `{pipeline}`: {detail}")]
    Parse { pipeline: String, detail: String },
    #[error("pipeline `{pipeline}` has no appsink: end it with `! appsink`")]
    NoAppsink { pipeline: String },
    #[error(
        "pipeline `{pipeline}` has several appsinks ({names}): name the one to read with `appsink`"
    )]
    SeveralAppsinks { pipeline: String, names: String },
    #[error("pipeline `{pipeline}` has no appsink named `{name}` (it has: {names})")]
    AppsinkNotFound {
        pipeline: String,
        name: String,
        names: String,
    },
    #[error("appsink `{appsink}` has caps `{caps}`, which take none of {ACCEPTED_CAPS}")]
    AppsinkCaps { appsink: String, caps: String },
    #[error("element `{element}`: {message}{}", element_detail(.debug.as_deref()))]
    Element {
        element: String,
        message: String,
        debug: Option<String>,
    },
    #[error("pipeline `{pipeline}` did not start ({detail}) and posted no error")]
    Start { pipeline: String, detail: String },
    #[error("appsink `{appsink}` frame {sequence}: {source}")]
    Caps {
        appsink: String,
        sequence: u64,
        source: UnsupportedCaps,
    },
    #[error("appsink `{appsink}` frame {sequence}: a sample without {missing}")]
    Incomplete {
        appsink: String,
        sequence: u64,
        missing: &'static str,
    },
}

/// The element's own details, and what to do when negotiation failed (the one failure
/// whose fix is always the same).
fn element_detail(debug: Option<&str>) -> String {
    let Some(debug) = debug else {
        return String::new();
    };
    if debug.contains("not-negotiated") {
        format!(
            " ({debug}); the appsink takes {ACCEPTED_CAPS}: put `videoconvert ! video/x-raw,format=RGB` or `jpegenc` before it"
        )
    } else {
        format!(" ({debug})")
    }
}
/// The pipeline's problem, in words, where it does not parse or has no usable appsink.
pub(super) fn parse_problem(config: &GstSourceConfig) -> Option<String> {
    open(&config.pipeline, config.appsink.as_deref())
        .err()
        .map(|e| e.to_string())
}

/// The node, to play its pipeline when the graph starts.
pub(super) fn unstarted(config: GstSourceConfig, ctx: &NodeContext) -> Built {
    let plan = GstSourcePlan {
        log: Arc::from(format!("gst:{}", ctx.node)),
        topic: Arc::from(ctx.node.as_str()),
        mode: ctx.mode,
        config,
    };
    Built::unstarted(move || Ok(Running::Source(Box::new(plan.play()?))))
}

/// The pipeline parsed and its appsink found; nothing is opened until it plays.
fn open(
    description: &str,
    name: Option<&str>,
) -> Result<(gst::Pipeline, gst_app::AppSink), GstSourceError> {
    gst::init().map_err(|e| GstSourceError::Init {
        detail: e.to_string(),
    })?;
    let parse = |detail: String| GstSourceError::Parse {
        pipeline: description.to_owned(),
        detail,
    };
    let element = gst::parse::launch(description).map_err(|e| parse(e.to_string()))?;
    let Ok(pipeline) = element.downcast::<gst::Pipeline>() else {
        return Err(parse(
            "one element alone: a pipeline needs a source and an appsink".into(),
        ));
    };
    let mut sinks: Vec<gst_app::AppSink> = pipeline
        .iterate_recurse()
        .into_iter()
        .filter_map(Result::ok)
        .filter_map(|e| e.downcast::<gst_app::AppSink>().ok())
        .collect();
    sinks.sort_by_key(|s| s.name());
    let names = || {
        sinks
            .iter()
            .map(|s| s.name().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let appsink = match (name, sinks.len()) {
        (_, 0) => {
            return Err(GstSourceError::NoAppsink {
                pipeline: description.to_owned(),
            });
        }
        (None, 1) => sinks[0].clone(),
        (None, _) => {
            return Err(GstSourceError::SeveralAppsinks {
                pipeline: description.to_owned(),
                names: names(),
            });
        }
        (Some(name), _) => match sinks.iter().find(|s| s.name() == name) {
            Some(s) => s.clone(),
            None => {
                return Err(GstSourceError::AppsinkNotFound {
                    pipeline: description.to_owned(),
                    name: name.to_owned(),
                    names: names(),
                });
            }
        },
    };
    let accepted = accepted_caps()?;
    match appsink.caps() {
        None => appsink.set_caps(Some(&accepted)),
        Some(caps) if !caps.can_intersect(&accepted) => {
            return Err(GstSourceError::AppsinkCaps {
                appsink: appsink.name().to_string(),
                caps: caps.to_string(),
            });
        }
        Some(_) => {}
    }
    Ok((pipeline, appsink))
}

fn accepted_caps() -> Result<gst::Caps, GstSourceError> {
    ACCEPTED_CAPS
        .parse::<gst::Caps>()
        .map_err(|e| GstSourceError::Init {
            detail: format!("the accepted caps do not parse: {e}"),
        })
}

/// The newest sample online, put there by the appsink's streaming thread.
#[derive(Default)]
struct Latest {
    /// The sample and its arrival index (counting every frame the pipeline delivered).
    slot: Mutex<Option<(u64, gst::Sample)>>,
    ready: Condvar,
    arrived: AtomicU64,
    /// Samples replaced in the slot before the graph took them.
    superseded: AtomicU64,
    eos: AtomicBool,
}

impl Latest {
    fn put(&self, sample: gst::Sample) {
        let mut slot = self.slot.lock().unwrap_or_else(|e| e.into_inner());
        let index = self.arrived.fetch_add(1, Ordering::Relaxed);
        if slot.replace((index, sample)).is_some() {
            self.superseded.fetch_add(1, Ordering::Relaxed);
        }
        self.ready.notify_one();
    }

    /// The newest sample, waiting up to `wait`; with the count superseded so far (read under
    /// the same lock, so it covers exactly the frames before this one).
    fn take(&self, wait: Duration) -> Option<(u64, gst::Sample, u64)> {
        let slot = self.slot.lock().unwrap_or_else(|e| e.into_inner());
        let (mut slot, _) = self
            .ready
            .wait_timeout_while(slot, wait, |s| {
                s.is_none() && !self.eos.load(Ordering::Relaxed)
            })
            .unwrap_or_else(|e| e.into_inner());
        let (index, sample) = slot.take()?;
        Some((index, sample, self.superseded.load(Ordering::Relaxed)))
    }

    fn end(&self) {
        let _slot = self.slot.lock().unwrap_or_else(|e| e.into_inner());
        self.eos.store(true, Ordering::Relaxed);
        self.ready.notify_one();
    }
}

/// The pipeline as it plays.
struct Playing {
    pipeline: gst::Pipeline,
    appsink: gst_app::AppSink,
    bus: gst::Bus,
}

/// A `gst-source` until it starts: what playing its pipeline and naming its frames needs.
struct GstSourcePlan {
    config: GstSourceConfig,
    mode: Mode,
    log: Arc<str>,
    topic: Arc<str>,
}

/// A started `gst-source`: its pipeline playing.
struct GstSourceNode {
    config: GstSourceConfig,
    mode: Mode,
    log: Arc<str>,
    topic: Arc<str>,
    playing: Playing,
    latest: Arc<Latest>,
    /// When the last frame came; before the first, when the pipeline started playing.
    last_frame: Instant,
    last_sequence: u64,
    received: u64,
    superseded_reported: u64,
    /// The wall clock's lead over the pipeline clock, and when it was read.
    offset: Option<(i128, Instant)>,
}

/// How often the offset between the pipeline clock and the wall clock is read again, so a
/// long run follows the wall clock's slewing.
const OFFSET_REFRESH: Duration = Duration::from_secs(1);

/// Why the pipeline stopped giving frames, from its bus.
enum BusNews {
    Nothing,
    Ended,
    Failed(GstSourceError),
}

fn element_error(
    message: &gst::Message,
    error: &gst::glib::Error,
    debug: Option<String>,
) -> GstSourceError {
    GstSourceError::Element {
        element: message
            .src()
            .map_or_else(|| "pipeline".to_owned(), |s| s.name().to_string()),
        message: error.to_string(),
        debug,
    }
}

fn read_bus(bus: &gst::Bus) -> BusNews {
    while let Some(message) = bus.pop_filtered(&[gst::MessageType::Error, gst::MessageType::Eos]) {
        match message.view() {
            gst::MessageView::Error(e) => {
                let debug = e.debug().map(|d| d.to_string());
                return BusNews::Failed(element_error(&message, &e.error(), debug));
            }
            gst::MessageView::Eos(_) => return BusNews::Ended,
            _ => {}
        }
    }
    BusNews::Nothing
}

impl GstSourcePlan {
    /// Plays the pipeline: the running source, holding it.
    fn play(self) -> Result<GstSourceNode, GstSourceError> {
        let latest = Arc::new(Latest::default());
        let (pipeline, appsink) = open(&self.config.pipeline, self.config.appsink.as_deref())?;
        appsink.set_sync(self.config.sync);
        match self.mode {
            Mode::Offline => {
                // A bounded queue that blocks the pipeline: every frame, none dropped.
                appsink.set_max_buffers(OFFLINE_QUEUE);
                appsink.set_drop(false);
            }
            Mode::Online => {
                let (latest, ended) = (latest.clone(), latest.clone());
                appsink.set_callbacks(
                    gst_app::AppSinkCallbacks::builder()
                        .new_sample(move |sink| {
                            let sample = sink.pull_sample().map_err(|_| gst::FlowError::Eos)?;
                            latest.put(sample);
                            Ok(gst::FlowSuccess::Ok)
                        })
                        .eos(move |_| ended.end())
                        .build(),
                );
            }
        }
        let bus = pipeline.bus().ok_or_else(|| GstSourceError::Start {
            pipeline: self.config.pipeline.clone(),
            detail: "it has no bus".into(),
        })?;
        if let Err(e) = pipeline.set_state(gst::State::Playing) {
            // The element that failed (a device that is not there) said why on the bus.
            let news =
                bus.timed_pop_filtered(gst::ClockTime::from_seconds(1), &[gst::MessageType::Error]);
            let _ = pipeline.set_state(gst::State::Null);
            if let Some(message) = news
                && let gst::MessageView::Error(err) = message.view()
            {
                let debug = err.debug().map(|d| d.to_string());
                return Err(element_error(&message, &err.error(), debug));
            }
            return Err(GstSourceError::Start {
                pipeline: self.config.pipeline.clone(),
                detail: e.to_string(),
            });
        }
        Ok(GstSourceNode {
            config: self.config,
            mode: self.mode,
            log: self.log,
            topic: self.topic,
            playing: Playing {
                pipeline,
                appsink,
                bus,
            },
            latest,
            last_frame: Instant::now(),
            last_sequence: 0,
            received: 0,
            superseded_reported: 0,
            offset: None,
        })
    }
}

impl GstSourceNode {
    /// A hold stamped now, named after the latest frame.
    fn hold(&self, reason: HoldReason) -> Frame {
        crate::operator::stream_end::hold_now(&self.log, &self.topic, self.last_sequence, reason)
    }

    /// The wall clock's lead over the pipeline clock, read again once a second; a reading
    /// the thread was preempted in is retried a few times, then the last good one is kept.
    fn offset(&mut self, clock: &gst::Clock) -> i128 {
        if let Some((offset, at)) = self.offset
            && at.elapsed() < OFFSET_REFRESH
        {
            return offset;
        }
        for _ in 0..8 {
            let before = wall_clock_nanos();
            let now = clock.time().nseconds();
            if let Some(offset) = clock_offset(before, now, wall_clock_nanos()) {
                self.offset = Some((offset, Instant::now()));
                return offset;
            }
        }
        match self.offset {
            Some((offset, _)) => offset,
            // Never a good reading: a wide one is still within its bracket.
            None => i128::from(wall_clock_nanos()) - i128::from(clock.time().nseconds()),
        }
    }

    /// The capture time of a sample on the wall clock: its timestamp as running time, plus
    /// the base time, is when it was captured on the pipeline clock, carried onto the wall by
    /// the clocks' offset. A sample with no timestamp gets the time now.
    fn capture_nanos(&mut self, sample: &gst::Sample) -> u64 {
        let running_time = sample.buffer().and_then(|b| b.pts()).and_then(|pts| {
            sample
                .segment()?
                .downcast_ref::<gst::ClockTime>()?
                .to_running_time(pts)
        });
        let pipeline = &self.playing.pipeline;
        match (running_time, pipeline.base_time(), pipeline.clock()) {
            (Some(running_time), Some(base), Some(clock)) => {
                let offset = self.offset(&clock);
                let captured = base.nseconds().saturating_add(running_time.nseconds());
                wall_from_clock(captured, offset)
            }
            _ => wall_clock_nanos(),
        }
    }

    /// The frame a sample makes; Err(hold detail) for a raw buffer of the wrong size.
    fn frame(
        &mut self,
        appsink: &str,
        sample: &gst::Sample,
        sequence: u64,
    ) -> Result<Result<(usize, Frame), RawSizeMismatch>, GstSourceError> {
        let appsink = || appsink.to_owned();
        let incomplete = |missing| GstSourceError::Incomplete {
            appsink: appsink(),
            sequence,
            missing,
        };
        let caps = sample.caps().ok_or_else(|| incomplete("caps"))?;
        let structure = caps.structure(0).ok_or_else(|| incomplete("caps"))?;
        let size = structure
            .get::<i32>("width")
            .ok()
            .zip(structure.get::<i32>("height").ok());
        let kind = sample_kind(
            structure.name().as_str(),
            structure.get::<&str>("format").ok(),
            size,
            &caps.to_string(),
        )
        .map_err(|source| GstSourceError::Caps {
            appsink: appsink(),
            sequence,
            source,
        })?;
        let buffer = sample
            .buffer_owned()
            .ok_or_else(|| incomplete("a buffer"))?;
        let mapped = buffer
            .into_mapped_buffer_readable()
            .map_err(|_| incomplete("readable memory"))?;
        let origin = FrameOrigin {
            log: self.log.clone(),
            topic: self.topic.clone(),
            sequence,
            stamp_nanos: self.capture_nanos(sample),
        };
        Ok(Ok(match kind {
            SampleKind::Compressed(format) => (
                COMPRESSED,
                Frame::CompressedImage(Arc::new(CompressedImage {
                    origin,
                    frame_id: Arc::from("camera"),
                    format,
                    // In place: the bytes stay in GStreamer's buffer until the frame is dropped.
                    data: bytes::Bytes::from_owner(mapped),
                })),
            ),
            SampleKind::Raw {
                format,
                width,
                height,
            } => {
                let pixels = match raw_layout(format, width, height, mapped.len()) {
                    Ok(RawLayout::Tight) => bytes::Bytes::from_owner(mapped),
                    Ok(RawLayout::Padded { stride }) => bytes::Bytes::from(repack(
                        &mapped,
                        width as usize * format.bytes_per_pixel(),
                        stride,
                    )),
                    Err(e) => return Ok(Err(e)),
                };
                let image = Image {
                    origin,
                    frame_id: Arc::from("camera"),
                    width,
                    height,
                    format,
                    pixels,
                    from_recorded: PixelMap::IDENTITY,
                    rectified_to: None,
                    encoded: None,
                };
                (RAW, Frame::Image(Arc::new(image)))
            }
        }))
    }

    /// The next sample and its sequence (its arrival index), waiting up to one poll.
    fn next_sample(&mut self, out: &mut Emitter) -> Option<(u64, gst::Sample)> {
        match self.mode {
            Mode::Offline => {
                let sample = self
                    .playing
                    .appsink
                    .try_pull_sample(gst::ClockTime::from_nseconds(POLL.as_nanos() as u64))?;
                Some((self.received, sample))
            }
            Mode::Online => {
                let (index, sample, superseded) = self.latest.take(POLL)?;
                let lost = superseded - self.superseded_reported;
                if self.config.keep_every_frame && lost > 0 {
                    for _ in 0..lost {
                        out.skip(SUPERSEDED, || {
                            format!(
                                "{lost} camera frame(s) replaced before frame {index} was taken: the recording lost them (the graph is slower than the camera, or the source is not live)"
                            )
                        });
                    }
                } else {
                    for _ in 0..lost {
                        out.filter(SUPERSEDED);
                    }
                }
                self.superseded_reported = superseded;
                Some((index, sample))
            }
        }
    }

    /// The camera is gone: the robot holds before the run stops on the error.
    fn fail(&self, e: GstSourceError, out: &mut Emitter) -> Result<Produced, BoxError> {
        let detail = e.to_string();
        out.skip("pipeline-failed", || detail);
        out.emit(HOLDS, self.hold(HoldReason::PeerLost))?;
        Err(e.into())
    }

    fn ended(&self) -> bool {
        match self.mode {
            Mode::Offline => self.playing.appsink.is_eos(),
            Mode::Online => self.latest.eos.load(Ordering::Relaxed),
        }
    }
}

impl Source for GstSourceNode {
    fn produce(&mut self, out: &mut Emitter) -> Result<Produced, BoxError> {
        if self.config.stream_end().all_taken(self.received) {
            return Ok(Produced::Done);
        }
        let bus = self.playing.bus.clone();
        let mut ended = false;
        match read_bus(&bus) {
            BusNews::Nothing => {}
            BusNews::Ended => ended = true,
            BusNews::Failed(e) => return self.fail(e, out),
        }
        if let Some((sequence, sample)) = self.next_sample(out) {
            let appsink = self.playing.appsink.name().to_string();
            self.received += 1;
            self.last_frame = Instant::now();
            self.last_sequence = sequence;
            match self.frame(&appsink, &sample, sequence)? {
                Ok((port, frame)) => out.emit(port, frame)?,
                Err(e) => {
                    // Counted, not fatal: the next frame may be whole. The robot holds meanwhile.
                    out.skip("malformed-frame", || format!("frame {sequence}: {e}"));
                    out.emit(HOLDS, self.hold(HoldReason::MalformedFrame))?;
                }
            }
            return Ok(Produced::More);
        }
        if ended || self.ended() {
            // A fatal streaming error (caps that cannot be negotiated, a device gone) is posted
            // on the bus before the source sends the EOS that ends the appsink, so the error
            // may have come while this call waited for a sample: look again, or a failed
            // pipeline would end as a complete stream.
            if let BusNews::Failed(e) = read_bus(&bus) {
                return self.fail(e, out);
            }
            return Ok(Produced::Done);
        }
        let idle = self.last_frame.elapsed();
        if self
            .config
            .stream_end()
            .silent_too_long(self.received, idle)
        {
            return Ok(Produced::Done);
        }
        Ok(Produced::More)
    }
}

/// The pipeline stops however the node ends: finished (`finish` takes the node), or dropped
/// unrun because another node failed to start.
impl Drop for GstSourceNode {
    fn drop(&mut self) {
        let _ = self.playing.pipeline.set_state(gst::State::Null);
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::OperatorKind;
    use crate::ops::gst_source::GstSource;

    #[test]
    fn port_indices_name_the_declared_ports() {
        crate::operator::assert_port_indices(
            GstSource::OUTPUTS,
            &[(RAW, "raw"), (COMPRESSED, "compressed"), (HOLDS, "holds")],
        );
    }

    /// Whether GStreamer and these elements are here; prints SKIPPED where not, and fails
    /// under CI, which installs them (`.ci/run`).
    fn gstreamer_or_skip(test: &str, elements: &[&str]) -> bool {
        let missing: Vec<&str> = match gst::init() {
            Ok(()) => elements
                .iter()
                .copied()
                .filter(|e| gst::ElementFactory::find(e).is_none())
                .collect(),
            Err(_) => vec!["GStreamer itself"],
        };
        if missing.is_empty() {
            return true;
        }
        assert!(
            std::env::var_os("CI").is_none(),
            "{test}: CI must have GStreamer with {missing:?} (.ci/run installs it)"
        );
        // Straight to stderr: the harness swallows a passing test's `eprintln!`.
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED {test}: GStreamer lacks {missing:?}; see docs/building.md"
        );
        false
    }

    fn plan(pipeline: &str, mode: Mode) -> GstSourcePlan {
        let mut ctx = crate::operator::test_context("camera", vec![]);
        ctx.mode = mode;
        let config = GstSourceConfig {
            pipeline: pipeline.to_owned(),
            appsink: None,
            sync: false,
            idle_secs: 0.0,
            first_frame_secs: 0.0,
            max_frames: 0,
            keep_every_frame: false,
        };
        let Ok(Built::Unstarted(_)) = GstSource::build(config.clone(), &ctx) else {
            panic!("gst-source builds a source that plays its pipeline when it starts");
        };
        GstSourcePlan {
            config,
            mode,
            log: Arc::from("gst:camera"),
            topic: Arc::from("camera"),
        }
    }

    #[test]
    fn online_the_newest_frame_wins_and_the_frames_it_replaced_are_counted() {
        let test = "online_the_newest_frame_wins_and_the_frames_it_replaced_are_counted";
        if !gstreamer_or_skip(test, &["videotestsrc", "appsink"]) {
            return;
        }
        let mut camera = plan(
            "videotestsrc is-live=true ! video/x-raw,format=RGB,width=32,height=24,framerate=100/1 ! appsink",
            Mode::Online,
        )
        .play()
        .unwrap();
        // Nothing is taken while ten frames arrive: whatever the machine's speed, all but the
        // newest were replaced.
        let waited = Instant::now();
        while camera.latest.arrived.load(Ordering::Relaxed) < 10 {
            assert!(waited.elapsed() < Duration::from_secs(60), "no frames came");
            std::thread::sleep(Duration::from_millis(5));
        }
        let (mut out, outputs, counters) = Emitter::capture(GstSource::OUTPUTS.len());
        assert_eq!(camera.produce(&mut out).unwrap(), Produced::More);
        let frames: Vec<Frame> = outputs[RAW].try_iter().collect();
        let [Frame::Image(image)] = frames.as_slice() else {
            panic!("one raw frame, got {frames:?}");
        };
        let sequence = image.origin.sequence;
        assert!(sequence >= 9, "the newest frame, got {sequence}");
        assert_eq!(
            (image.width, image.height, image.pixels.len()),
            (32, 24, 32 * 24 * 3)
        );
        let superseded = counters.filtered.lock().unwrap().get(SUPERSEDED).copied();
        assert_eq!(
            superseded,
            Some(sequence),
            "every earlier frame was replaced"
        );
        Box::new(camera)
            .finish(crate::operator::Outcome::Complete)
            .unwrap();
    }

    #[test]
    fn offline_every_frame_comes_in_order_then_the_stream_ends() {
        let test = "offline_every_frame_comes_in_order_then_the_stream_ends";
        if !gstreamer_or_skip(test, &["videotestsrc", "appsink"]) {
            return;
        }
        let mut camera = plan(
            "videotestsrc num-buffers=25 ! video/x-raw,format=GRAY8,width=8,height=6,framerate=30/1 ! appsink",
            Mode::Offline,
        )
        .play()
        .unwrap();
        let (mut out, outputs, counters) = Emitter::capture(GstSource::OUTPUTS.len());
        while camera.produce(&mut out).unwrap() == Produced::More {}
        let stamps: Vec<(u64, u64)> = outputs[RAW]
            .try_iter()
            .map(|f| {
                let o = f.origin();
                (o.sequence, o.stamp_nanos)
            })
            .collect();
        assert_eq!(
            stamps.iter().map(|s| s.0).collect::<Vec<_>>(),
            (0..25).collect::<Vec<_>>()
        );
        // The stamps are the buffers' timestamps, 1/30 s apart, not when they were pulled;
        // a fresh reading of the clocks' offset may move them by its bracket, no more.
        let tolerance = crate::ops::gst_source::frames::MAX_BRACKET_NANOS as i64 + 1_000;
        for pair in stamps.windows(2) {
            let step = pair[1].1 as i64 - pair[0].1 as i64;
            assert!((step - 33_333_333).abs() < tolerance, "step {step} ns");
        }
        assert!(counters.filtered.lock().unwrap().is_empty());
    }
}
