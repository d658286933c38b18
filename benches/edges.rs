//! One 6 MiB frame at a time over an edge of a graph, three ways in one run (issue 24 item 5):
//!
//! - **in one process**: the runtime's in-process edge (`Emitter::emit` into the consumer's
//!   queue, a pointer hand-off), consumer on another thread;
//! - **across processes**: the graph's shared-memory edge as `to-process` and `from-process`
//!   use it (`ShmPublisher::open_edge` + `publish_frame`, `ShmSubscriber::open_edge` +
//!   `receive_frame`, the frame decoded with its pixels left in the sample), consumer in a
//!   child process; once spinning on the queue, once waiting as `from-process` does (on the
//!   edge's iceoryx2 wake-up event, woken by the producer's send);
//! - **iceoryx2 bare**: its own publish/subscribe of a byte slice, loan, write, send,
//!   receive, consumer in a child process: the floor the edge is measured against.
//!
//! Every path writes the frame's pixels once (into a new buffer in one process, into the
//! loaned sample across processes). Per frame, on the wall clock (the same clock in both
//! processes): `write` is the producer's write of the pixels, `hand-over` from just before
//! the send to the consumer holding the frame, `total` the two. Consumers read the first and last pixel in
//! place. For scale, dora-rs publishes 889 us for a 4 MB message between two of its nodes
//! (its own benchmark, on its own machine; not re-measured here).
//!
//! Run: `cargo bench --bench edges [-- --frames N --rate-hz R --json FILE]`.

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use dmdflow::clock::wall_clock_nanos;
use dmdflow::frame::{Frame, FrameOrigin, Image, PixelFormat, PixelMap};
use dmdflow::transport::shm::edge::{EdgeSample, EdgeService, encode_frame};
use dmdflow::transport::shm::{ShmPublisher, ShmSubscriber};
use dmdflow::transport::{EdgePolicy, Emitter};
use iceoryx2::prelude::*;

/// 2048 x 1024 RGB8: 6 MiB of pixels.
const WIDTH: u32 = 2048;
const HEIGHT: u32 = 1024;
const BYTES: usize = WIDTH as usize * HEIGHT as usize * 3;
/// How long `from-process` waits on its edge's wake-up at a time (`runtime::process`).
const PROXY_WAIT: Duration = Duration::from_millis(10);
/// How long a consumer waits for all its frames.
const CONSUMER_LIMIT: Duration = Duration::from_secs(120);

struct Settings {
    frames: u64,
    rate_hz: f64,
    json: Option<std::path::PathBuf>,
}

fn settings(args: &[String]) -> Settings {
    let mut s = Settings {
        frames: 300,
        rate_hz: 100.0,
        json: None,
    };
    let mut i = 0;
    while i < args.len() {
        let value = || args.get(i + 1).cloned().unwrap_or_default();
        match args[i].as_str() {
            "--frames" => s.frames = value().parse().expect("--frames N"),
            "--rate-hz" => s.rate_hz = value().parse().expect("--rate-hz R"),
            "--json" => s.json = Some(value().into()),
            // cargo bench's own flag.
            "--bench" => {
                i += 1;
                continue;
            }
            other => panic!("unknown argument `{other}`"),
        }
        i += 2;
    }
    s
}

/// Per frame: when the producer began writing it and when it sent it (the pixels written).
struct Sent {
    began: u64,
    sent: u64,
}

/// Per frame: when the producer sent it as the sample says (0 where it does not), and when
/// the consumer held it.
type Received = Vec<(u64, u64)>;

#[derive(serde::Serialize)]
struct Summary {
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
}

fn summary(mut us: Vec<f64>) -> Summary {
    us.sort_by(f64::total_cmp);
    let at = |q: f64| us[((q * us.len() as f64).ceil() as usize).clamp(1, us.len()) - 1];
    Summary {
        p50_us: at(0.5),
        p99_us: at(0.99),
        max_us: us.last().copied().unwrap_or(0.0),
    }
}

#[derive(serde::Serialize)]
struct PathResult {
    path: &'static str,
    write: Summary,
    hand_over: Summary,
    total: Summary,
}

fn result(path: &'static str, sent: &[Sent], received: &Received) -> PathResult {
    assert_eq!(sent.len(), received.len(), "{path}: frames lost");
    let us = |from: u64, to: u64| to.saturating_sub(from) as f64 / 1e3;
    // The sample's own send stamp where it carries one (taken inside the edge's publish).
    let sent_at = |s: &Sent, r: &(u64, u64)| if r.0 > 0 { r.0 } else { s.sent };
    let pairs = || sent.iter().zip(received);
    PathResult {
        path,
        write: summary(pairs().map(|(s, r)| us(s.began, sent_at(s, r))).collect()),
        hand_over: summary(pairs().map(|(s, r)| us(sent_at(s, r), r.1)).collect()),
        total: summary(pairs().map(|(s, r)| us(s.began, r.1)).collect()),
    }
}

/// The producer's pace: frame i is due i periods after the start.
fn pace(started: Instant, period: Duration, i: u64) {
    let due = started + period.mul_f64(i as f64);
    while Instant::now() < due {
        std::thread::sleep(Duration::from_micros(50));
    }
}

fn image(pixels: bytes::Bytes, sequence: u64) -> Frame {
    Frame::Image(Arc::new(Image {
        origin: FrameOrigin {
            log: Arc::from("bench"),
            topic: Arc::from("/camera"),
            sequence,
            stamp_nanos: wall_clock_nanos(),
        },
        frame_id: Arc::from("camera"),
        width: WIDTH,
        height: HEIGHT,
        format: PixelFormat::Rgb8,
        pixels,
        from_recorded: PixelMap::IDENTITY,
        rectified_to: None,
        encoded: None,
    }))
}

/// The runtime's in-process edge, consumer on its own thread.
fn in_process(s: &Settings) -> PathResult {
    let (mut emitter, mut receivers, _) = Emitter::capture(1);
    let rx = receivers.remove(0);
    let frames = s.frames;
    let consumer = std::thread::Builder::new()
        .name("bench-consumer".into())
        .spawn(move || {
            let mut received = Vec::new();
            let mut touched = 0u64;
            for _ in 0..frames {
                let frame = rx.recv().expect("a frame");
                received.push((0, wall_clock_nanos()));
                let pixels = frame.payload_bytes().expect("pixels");
                touched += u64::from(pixels[0]) + u64::from(pixels[pixels.len() - 1]);
            }
            std::hint::black_box(touched);
            received
        })
        .expect("start the consumer thread");
    let source = vec![7u8; BYTES];
    let period = Duration::from_secs_f64(1.0 / s.rate_hz);
    let started = Instant::now();
    let mut sent = Vec::new();
    for i in 0..frames {
        pace(started, period, i);
        let began = wall_clock_nanos();
        let mut pixels = source.clone();
        pixels[0] = i as u8;
        let frame = image(bytes::Bytes::from(pixels), i);
        let at = wall_clock_nanos();
        emitter.emit(0, frame).expect("emit");
        sent.push(Sent { began, sent: at });
    }
    let received = consumer.join().expect("the consumer thread");
    result("in one process (runtime edge)", &sent, &received)
}

fn edge_service(name: &str) -> EdgeService {
    EdgeService {
        graph: "bench-edges".into(),
        edge: format!("camera.image -> {name}.images"),
        fingerprint: format!("{:064x}", u128::from(std::process::id())),
        policy: EdgePolicy::Block,
        capacity: 4,
    }
}

/// Starts this bench as the consumer of `mode` in a child process; returns it once it said
/// it is subscribed.
fn consumer_process(mode: &str, service: &str, frames: u64) -> std::process::Child {
    let mut child = Command::new(std::env::current_exe().expect("the bench executable"))
        .args(["--child", mode, service, &frames.to_string()])
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the consumer process");
    let mut line = String::new();
    let stdout = child.stdout.as_mut().expect("its stdout");
    let mut reader = BufReader::new(stdout);
    reader.read_line(&mut line).expect("its ready line");
    assert_eq!(line.trim(), "ready", "the consumer said `{line}`");
    child
}

fn received_from(child: std::process::Child) -> Received {
    let out = child.wait_with_output().expect("the consumer's results");
    assert!(out.status.success(), "the consumer failed");
    String::from_utf8_lossy(&out.stdout)
        .split_whitespace()
        .map(|pair| {
            let (sent, received) = pair.split_once(':').expect("sent:received");
            (
                sent.parse().expect("a time"),
                received.parse().expect("a time"),
            )
        })
        .collect()
}

/// The graph's shared-memory edge, consumer in a child process spinning (`spin`) or waiting
/// as `from-process` does.
fn across_processes(s: &Settings, spin: bool) -> PathResult {
    let mode = if spin { "edge-spin" } else { "edge-wait" };
    let service = edge_service(mode);
    let publisher = ShmPublisher::open_edge(&service).expect("open the edge");
    let name = format!("{}|{}|{}", service.graph, service.edge, service.fingerprint);
    let child = consumer_process(mode, &name, s.frames);
    while publisher.subscribers() == 0 {
        std::thread::sleep(Duration::from_millis(1));
    }
    let source = bytes::Bytes::from(vec![7u8; BYTES]);
    let period = Duration::from_secs_f64(1.0 / s.rate_hz);
    let started = Instant::now();
    let mut sent = Vec::new();
    for i in 0..s.frames {
        pace(started, period, i);
        let frame = image(source.clone(), i);
        let began = wall_clock_nanos();
        let wire = encode_frame(&frame, i).expect("an image crosses");
        publisher.publish_frame(&wire).expect("publish");
        // The send time the consumer reads from the sample replaces this one.
        sent.push(Sent { began, sent: 0 });
    }
    let received = received_from(child);
    let path = if spin {
        "across processes (graph edge, consumer spinning)"
    } else {
        "across processes (graph edge, consumer waiting as from-process)"
    };
    result(path, &sent, &received)
}

type BareService = iceoryx2::service::ipc::Service;

fn bare_factory(
    node: &Node<BareService>,
    name: &str,
) -> iceoryx2::service::port_factory::publish_subscribe::PortFactory<BareService, [u8], ()> {
    node.service_builder(&ServiceName::new(name).expect("a service name"))
        .publish_subscribe::<[u8]>()
        .subscriber_max_buffer_size(4)
        .open_or_create()
        .expect("the bare service")
}

/// iceoryx2's own publish/subscribe, consumer in a child process spinning.
fn bare(s: &Settings) -> PathResult {
    set_log_level(LogLevel::Error);
    let name = format!("dmdflow/bench/edges/bare/{}", std::process::id());
    let node = NodeBuilder::new().create::<BareService>().expect("a node");
    let factory = bare_factory(&node, &name);
    let publisher = factory
        .publisher_builder()
        .initial_max_slice_len(BYTES)
        .create()
        .expect("a publisher");
    let child = consumer_process("bare", &name, s.frames);
    while factory.dynamic_config().number_of_subscribers() == 0 {
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut source = vec![7u8; BYTES];
    let period = Duration::from_secs_f64(1.0 / s.rate_hz);
    let started = Instant::now();
    let mut sent = Vec::new();
    for i in 0..s.frames {
        pace(started, period, i);
        source[0] = i as u8;
        let began = wall_clock_nanos();
        let sample = publisher.loan_slice_uninit(BYTES).expect("loan");
        let sample = sample.write_from_slice(&source);
        let at = wall_clock_nanos();
        sample.send().expect("send");
        sent.push(Sent { began, sent: at });
    }
    let received = received_from(child);
    result("iceoryx2 bare publish/subscribe", &sent, &received)
}

/// The consumer side, in the child process: says `ready` once subscribed, takes `frames`
/// frames, then prints when it held each.
fn child(mode: &str, service: &str, frames: u64) {
    let mut received: Received = Vec::new();
    let mut touched = 0u64;
    let started = Instant::now();
    let ready = || {
        let mut out = std::io::stdout();
        writeln!(out, "ready").expect("stdout");
        out.flush().expect("stdout");
    };
    match mode {
        "bare" => {
            set_log_level(LogLevel::Error);
            let node = NodeBuilder::new().create::<BareService>().expect("a node");
            let factory = bare_factory(&node, service);
            let subscriber = factory.subscriber_builder().create().expect("a subscriber");
            ready();
            while (received.len() as u64) < frames && started.elapsed() < CONSUMER_LIMIT {
                match subscriber.receive().expect("receive") {
                    Some(sample) => {
                        received.push((0, wall_clock_nanos()));
                        let pixels = sample.payload();
                        touched += u64::from(pixels[0]) + u64::from(pixels[pixels.len() - 1]);
                    }
                    None => std::hint::spin_loop(),
                }
            }
        }
        "edge-spin" | "edge-wait" => {
            let mut parts = service.split('|');
            let (graph, edge, fingerprint) = (
                parts.next().unwrap_or_default(),
                parts.next().unwrap_or_default(),
                parts.next().unwrap_or_default(),
            );
            let service = EdgeService {
                graph: graph.into(),
                edge: edge.into(),
                fingerprint: fingerprint.into(),
                policy: EdgePolicy::Block,
                capacity: 4,
            };
            let subscriber = ShmSubscriber::open_edge(&service).expect("open the edge");
            ready();
            while (received.len() as u64) < frames && started.elapsed() < CONSUMER_LIMIT {
                match subscriber.receive_frame_sent().expect("receive") {
                    Some((_, sent, EdgeSample::Frame(frame))) => {
                        received.push((sent, wall_clock_nanos()));
                        let pixels = frame.payload_bytes().expect("pixels");
                        touched += u64::from(pixels[0]) + u64::from(pixels[pixels.len() - 1]);
                    }
                    Some((_, _, EdgeSample::End)) => break,
                    None if mode == "edge-wait" => {
                        subscriber.wait_for_frame(PROXY_WAIT).expect("wait")
                    }
                    None => std::hint::spin_loop(),
                }
            }
        }
        other => panic!("unknown consumer `{other}`"),
    }
    std::hint::black_box(touched);
    let text: Vec<String> = received.iter().map(|(s, r)| format!("{s}:{r}")).collect();
    println!("{}", text.join(" "));
}

fn print(r: &PathResult, bare: &PathResult) {
    let f = |s: &Summary| format!("p50 {:8.1} us  p99 {:8.1} us", s.p50_us, s.p99_us);
    println!("{}", r.path);
    println!("  write (pixels in, sent)   {}", f(&r.write));
    println!(
        "  hand-over (to consumer)   {}   {:.2}x bare p50, {:.2}x bare p99",
        f(&r.hand_over),
        r.hand_over.p50_us / bare.hand_over.p50_us.max(1e-9),
        r.hand_over.p99_us / bare.hand_over.p99_us.max(1e-9)
    );
    println!(
        "  total                     {}   {:.2}x bare p50",
        f(&r.total),
        r.total.p50_us / bare.total.p50_us.max(1e-9)
    );
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("--child") {
        let frames = args[3].parse().expect("frames");
        child(&args[1], &args[2], frames);
        return;
    }
    let s = settings(&args);
    eprintln!(
        "{} frames of {BYTES} bytes ({WIDTH}x{HEIGHT} RGB8) at {} Hz per path",
        s.frames, s.rate_hz
    );
    let bare = bare(&s);
    let results = [
        in_process(&s),
        across_processes(&s, true),
        across_processes(&s, false),
    ];
    print(&bare, &bare);
    for r in &results {
        print(r, &bare);
    }
    println!(
        "anchor: dora-rs publishes 889 us for a 4 MB message between two of its nodes (not measured here)"
    );
    if let Some(path) = &s.json {
        let json = serde_json::json!({
            "frames": s.frames,
            "bytes": BYTES,
            "rate_hz": s.rate_hz,
            "bare": bare,
            "paths": results,
            "anchor_dora_4mb_us": 889,
        });
        std::fs::write(path, serde_json::to_string_pretty(&json).expect("json"))
            .expect("write the json");
    }
}
