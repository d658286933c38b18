//! The engine side of the bridge: a named thread that reads the engine's action records from
//! its iceoryx2 service and hands them to the 1 kHz loop, so shared-memory reads never sit in
//! the loop itself.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{Sender, TrySendError};

use super::bridge::BridgeInput;
use crate::transport::shm::{ShmEncoding, ShmError, ShmSubscriber, decode_action};

/// What the reader saw.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ReaderReport {
    pub received: u64,
    pub malformed: u64,
    /// Records the loop had no room for (it takes them every millisecond, so none expected).
    pub dropped: u64,
    /// A failure of the subscriber itself, which ends the reader (the loop then holds).
    pub error: Option<String>,
}

/// Subscribes to `service` now (so a bad name fails at once) and reads it on a thread until
/// `stop` is set or the loop is gone.
pub fn spawn_reader(
    service: &str,
    to_loop: Sender<BridgeInput>,
    stop: Arc<AtomicBool>,
) -> Result<JoinHandle<ReaderReport>, ShmError> {
    let subscriber = ShmSubscriber::open(service)?;
    let thread = std::thread::Builder::new()
        .name("franka-actions".into())
        .spawn(move || read(&subscriber, &to_loop, &stop));
    thread.map_err(|e| ShmError::Port {
        service: service.to_owned(),
        action: "start the reader thread",
        detail: e.to_string(),
    })
}

fn read(
    subscriber: &ShmSubscriber,
    to_loop: &Sender<BridgeInput>,
    stop: &AtomicBool,
) -> ReaderReport {
    let mut report = ReaderReport::default();
    while !stop.load(Ordering::SeqCst) {
        let sample = match subscriber.receive() {
            Ok(Some(sample)) => sample,
            // Waits for the engine's wake-up; a short wait keeps the stop flag looked at.
            Ok(None) => {
                if let Err(e) = subscriber.wait_for_frame(Duration::from_millis(10)) {
                    report.error = Some(e.to_string());
                    break;
                }
                continue;
            }
            Err(e) => {
                report.error = Some(e.to_string());
                break;
            }
        };
        let (header, payload) = sample;
        report.received += 1;
        let input = if header.encoding != ShmEncoding::Action {
            report.malformed += 1;
            BridgeInput::Malformed {
                detail: format!("a {:?} frame on the action service", header.encoding),
            }
        } else {
            match decode_action(&payload) {
                Ok(record) => BridgeInput::Action {
                    record,
                    stamp_nanos: header.stamp_nanos,
                },
                Err(error) => {
                    report.malformed += 1;
                    BridgeInput::Malformed {
                        detail: error.to_string(),
                    }
                }
            }
        };
        match to_loop.try_send(input) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => report.dropped += 1,
            Err(TrySendError::Disconnected(_)) => break,
        }
    }
    report
}
