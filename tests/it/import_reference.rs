//! `dmdflow import reference`: a reference-layout folder made from a recorder log imports to
//! an MCAP log with the same images (byte for byte), the same poses and the gripper states,
//! which the augmentation graph then carries into its labels; from `raw_labels.json` as from
//! a camera trajectory, and with both only where they agree.

use crate::support;
use support::dmdflow;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use dmdflow::codecs::Message;
use dmdflow::mcapio::{LogReader, ReadOptions};
use dmdflow::ops::pose_join::{GripperStates, load_gripper_states};
use support::reference_layout::{self, Layout};

fn record(dir: &Path, seed: u64) -> PathBuf {
    let out = dir.join(format!("rec-{seed}.mcap"));
    support::record_small(&out, seed, 15);
    out
}

struct Imported {
    stamps: Vec<u64>,
    images: Vec<Vec<u8>>,
    poses: Vec<nalgebra::Isometry3<f64>>,
    calibration: Option<(u32, u32, f64)>,
}

fn read_imported(log: &Path) -> Imported {
    // `/gripper` has no codec (pose-join reads it raw): name the camera topics.
    let options = ReadOptions {
        topics: ["/camera/image", "/camera/pose", "/camera/calibration"]
            .map(String::from)
            .to_vec(),
        ..ReadOptions::default()
    };
    let reader = LogReader::open(log, &options).unwrap_or_else(|e| panic!("{e}"));
    let mut out = Imported {
        stamps: Vec::new(),
        images: Vec::new(),
        poses: Vec::new(),
        calibration: None,
    };
    for m in reader {
        match m.unwrap().message.unwrap() {
            Message::CompressedImage(i) => {
                out.stamps.push(i.stamp_nanos);
                out.images.push(i.data);
            }
            Message::Pose(p) => out.poses.push(
                dmdflow::geometry::isometry_from_xyz_quat_xyzw(p.translation, p.rotation_xyzw)
                    .unwrap(),
            ),
            Message::Calibration(c) => out.calibration = Some((c.width, c.height, c.k[0])),
            _ => {}
        }
    }
    out
}

/// Imports at the recorder's 10 Hz (the rate of the logs these folders are made from).
fn import(dir: &Path, out: &Path) -> std::process::Output {
    import_with(dir, out, &["--rate-hz", "10"])
}

fn import_with(dir: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    dmdflow()
        .args(["import", "reference"])
        .arg(dir)
        .arg("--out")
        .arg(out)
        .args(["--intrinsics", "52,52,32,24"])
        // These logs are short: the reference's 60-frame gate is tested in tests/it/reallogs.rs.
        .args(["--min-valid", "1"])
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn orbslam_csv_folder_imports_with_the_originals_images_poses_and_gripper() {
    let tmp = tempfile::tempdir().unwrap();
    let frames = reference_layout::log_frames(&record(tmp.path(), 3));
    let n = frames.len();
    let lost: BTreeSet<usize> = [4].into();
    let folder = tmp.path().join("ref/demo_a");
    reference_layout::write(&frames, &folder, Layout::OrbSlamCsv, &lost);
    let out = tmp.path().join("imported");
    let run = import(&folder, &out);
    let stdout = String::from_utf8_lossy(&run.stdout);
    // A lost frame is data the log does not get: counted, named, exit code 3.
    assert_eq!(
        run.status.code(),
        Some(3),
        "{stdout}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        stdout.contains("1 images dropped (no valid pose for the frame)"),
        "{stdout}"
    );

    let log = out.join("demo_a.mcap");
    let got = read_imported(&log);
    let kept: Vec<usize> = (0..n).filter(|k| !lost.contains(k)).collect();
    assert_eq!(got.images.len(), kept.len());
    assert_eq!(got.calibration, Some((64, 48, 52.0)));
    for (i, &k) in kept.iter().enumerate() {
        assert!(
            got.images[i] == frames[k].jpeg,
            "frame {k}: JPEG bytes differ"
        );
        assert_eq!(got.stamps[i], frames[k].stamp_nanos, "frame {k}: stamp");
        let (a, b) = (&got.poses[i], &frames[k].world_from_camera);
        assert_eq!(
            a.translation.vector, b.translation.vector,
            "frame {k}: position"
        );
        // The quaternion is renormalised on reading: equal to the last bit or two.
        let d = (a.rotation.coords - b.rotation.coords).norm();
        assert!(d < 1e-15, "frame {k}: rotation differs by {d}");
    }
    let GripperStates::ByStamp(states) = load_gripper_states(&log).unwrap() else {
        panic!("an MCAP gives states by stamp")
    };
    for &k in &kept {
        let want = f64::from(reference_layout::gripper_state(k, n));
        assert_eq!(states.get(&frames[k].stamp_nanos), Some(&want), "frame {k}");
    }

    // The augmentation graph over the imported log labels each sample with its gripper state;
    // the frame taken while the gripper closes keeps its real view but has no synthesized
    // ones.
    let bulk = tmp.path().join("bulk");
    let run = dmdflow()
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["--quiet", "run", "graphs/augment.toml", "--inputs"])
        .arg(format!("{}/*.mcap", out.display()))
        .arg("--out")
        .arg(&bulk)
        .output()
        .unwrap();
    assert_eq!(
        run.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let index = std::fs::read_to_string(bulk.join("index.jsonl")).unwrap();
    let mut labelled = 0;
    let mut closing_real = 0;
    for line in index.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(v["input"], "demo_a.mcap");
        let frame = v["frame"].as_u64().unwrap() as usize;
        // Frame numbers in the imported log count its images, which skip the lost one.
        let k = kept[frame];
        if k == n / 2 {
            assert_eq!(
                v["kind"], "real",
                "the closing frame is no synthesis source: {line}"
            );
            closing_real += 1;
        }
        let want = f64::from(reference_layout::gripper_state(k, n));
        assert_eq!(v["label"]["gripper"].as_f64(), Some(want), "{line}");
        labelled += 1;
    }
    assert!(labelled > 0);
    assert_eq!(closing_real, 1, "the closing frame's real view stays");
}

#[test]
fn colmap_folder_imports_with_the_originals_images_and_poses() {
    let tmp = tempfile::tempdir().unwrap();
    let frames = reference_layout::log_frames(&record(tmp.path(), 5));
    let folder = tmp.path().join("demo_c");
    reference_layout::write(&frames, &folder, Layout::Colmap, &BTreeSet::new());
    let out = tmp.path().join("imported");
    let run = import(&folder, &out);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let got = read_imported(&out.join("demo_c.mcap"));
    assert_eq!(got.images.len(), frames.len());
    for (k, f) in frames.iter().enumerate() {
        assert!(got.images[k] == f.jpeg, "frame {k}: JPEG bytes differ");
        // COLMAP has no times: frames are stamped at --rate-hz (10 Hz here).
        assert_eq!(got.stamps[k], k as u64 * 100_000_000);
        // camera_from_world written, inverted on reading: equal to float rounding.
        let (a, b) = (&got.poses[k], &f.world_from_camera);
        assert!(
            (a.translation.vector - b.translation.vector).norm() < 1e-12,
            "frame {k}"
        );
        assert!(
            (a.rotation.inverse() * b.rotation).angle() < 1e-9,
            "frame {k}"
        );
    }
}

#[test]
fn a_folder_without_a_trajectory_is_an_error_naming_what_is_expected() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(tmp.path().join("demo/images")).unwrap();
    let run = import(&tmp.path().join("demo"), &tmp.path().join("out"));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(3));
    assert!(
        stderr.contains(
            "demo: no raw_labels.json (the reference's poses), camera_trajectory.csv (ORB-SLAM3/UMI) or sparse/0/images.txt (COLMAP)"
        ),
        "{stderr}"
    );
}

/// The recorder log as a reference folder with `raw_labels.json` alone (frames in `lost`
/// unlabelled), as the reference's own layout is.
fn raw_labels_folder(
    tmp: &Path,
    seed: u64,
    lost: &BTreeSet<usize>,
) -> (Vec<reference_layout::LogFrame>, PathBuf) {
    let frames = reference_layout::log_frames(&record(tmp, seed));
    let folder = tmp.join("demo_r");
    reference_layout::write(&frames, &folder, Layout::OrbSlamCsv, &BTreeSet::new());
    std::fs::remove_file(folder.join("camera_trajectory.csv")).unwrap();
    reference_layout::write_raw_labels(&frames, &folder, lost);
    (frames, folder)
}

#[test]
fn raw_labels_folder_imports_with_the_originals_poses_and_an_unlabelled_image_is_dropped() {
    let tmp = tempfile::tempdir().unwrap();
    let lost: BTreeSet<usize> = [6].into();
    let (frames, folder) = raw_labels_folder(tmp.path(), 7, &lost);
    let out = tmp.path().join("imported");
    let run = import(&folder, &out);
    let stdout = String::from_utf8_lossy(&run.stdout);
    // An image without a label is what the reference's trainer never sees (its black-listed
    // frames): dropped and counted like a lost frame, exit code 3.
    assert_eq!(
        run.status.code(),
        Some(3),
        "{stdout}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        stdout.contains("1 images dropped (no pose in raw_labels.json)"),
        "{stdout}"
    );
    assert!(
        stdout.contains("poses from raw_labels.json, stamped at 10 Hz (--rate-hz)"),
        "{stdout}"
    );
    let got = read_imported(&out.join("demo_r.mcap"));
    let kept: Vec<usize> = (0..frames.len()).filter(|k| !lost.contains(k)).collect();
    assert_eq!(got.images.len(), kept.len());
    for (i, &k) in kept.iter().enumerate() {
        assert!(
            got.images[i] == frames[k].jpeg,
            "frame {k}: JPEG bytes differ"
        );
        // raw_labels.json has no times: frames are stamped at --rate-hz (10 Hz here),
        // so the lost frame leaves its gap.
        assert_eq!(got.stamps[i], k as u64 * 100_000_000, "frame {k}");
        let (a, b) = (&got.poses[i], &frames[k].world_from_camera);
        assert!(
            (a.translation.vector - b.translation.vector).norm() < 1e-12,
            "frame {k}"
        );
        assert!(
            (a.rotation.inverse() * b.rotation).angle() < 1e-9,
            "frame {k}"
        );
    }
}

#[test]
fn raw_labels_beside_a_csv_give_the_poses_and_the_csv_the_stamps_only_where_they_agree() {
    let tmp = tempfile::tempdir().unwrap();
    let frames = reference_layout::log_frames(&record(tmp.path(), 9));
    let folder = tmp.path().join("demo_b");
    reference_layout::write(&frames, &folder, Layout::OrbSlamCsv, &BTreeSet::new());
    reference_layout::write_raw_labels(&frames, &folder, &BTreeSet::new());
    let out = tmp.path().join("imported");
    let run = import(&folder, &out);
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert_eq!(
        run.status.code(),
        Some(0),
        "{stdout}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        stdout.contains("poses from raw_labels.json, stamped from camera_trajectory.csv"),
        "{stdout}"
    );
    let got = read_imported(&out.join("demo_b.mcap"));
    let stamps: Vec<u64> = frames.iter().map(|f| f.stamp_nanos).collect();
    assert_eq!(got.stamps, stamps);

    // One camera moved by 1 mm in raw_labels.json only: which file is right cannot be told.
    let mut moved: Vec<reference_layout::LogFrame> = frames
        .iter()
        .map(|f| reference_layout::LogFrame {
            stamp_nanos: f.stamp_nanos,
            jpeg: f.jpeg.clone(),
            world_from_camera: f.world_from_camera,
        })
        .collect();
    moved[3].world_from_camera.translation.vector.x += 0.001;
    reference_layout::write_raw_labels(&moved, &folder, &BTreeSet::new());
    let run = import(&folder, &tmp.path().join("refused"));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "{stderr}");
    for want in [
        "raw_labels.json and ",
        "camera_trajectory.csv disagree on 1 image(s), the first 00003.jpg: the camera is at (",
        "1.000e-3 apart",
        "remove the one that is wrong",
    ] {
        assert!(stderr.contains(want), "{want}\n{stderr}");
    }
    assert!(!tmp.path().join("refused/demo_b.mcap").exists());

    // A frame labelled in raw_labels.json but lost in the csv is a disagreement too.
    reference_layout::write(&frames, &folder, Layout::OrbSlamCsv, &BTreeSet::from([5]));
    reference_layout::write_raw_labels(&frames, &folder, &BTreeSet::new());
    let run = import(&folder, &tmp.path().join("refused"));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("the first 00005.jpg: raw_labels.json has its pose, camera_trajectory.csv none (no row, or a lost one)"),
        "{stderr}"
    );
}

#[test]
fn a_label_without_its_image_and_a_bad_entry_are_errors_naming_the_file_and_key() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, folder) = raw_labels_folder(tmp.path(), 11, &BTreeSet::new());
    std::fs::remove_file(folder.join("images/00002.jpg")).unwrap();
    let run = import(&folder, &tmp.path().join("out"));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "{stderr}");
    assert!(
        stderr.contains(
            "demo_r/raw_labels.json: key `00002.jpg` names no image in the folder's images/"
        ),
        "{stderr}"
    );
    // A malformed entry: the file, the key and what was expected, not a panic.
    std::fs::write(
        folder.join("raw_labels.json"),
        r#"{"00000.jpg": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1]]}"#,
    )
    .unwrap();
    let run = import(&folder, &tmp.path().join("out"));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("demo_r/raw_labels.json: key `00000.jpg`: expected 4 rows of 4 numbers"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn a_folder_whose_poses_have_no_times_is_refused_without_a_rate_and_stamped_at_the_stated_one() {
    let tmp = tempfile::tempdir().unwrap();
    let (frames, folder) = raw_labels_folder(tmp.path(), 8, &BTreeSet::new());
    // No rate: refused as a usage error, naming the flag and the reference's rate, and
    // nothing is written (a guessed rate would silently change horizons set in seconds).
    let refused = tmp.path().join("refused");
    let run = import_with(&folder, &refused, &[]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("demo_r"), "{stderr}");
    assert!(stderr.contains("pass --rate-hz"), "{stderr}");
    assert!(stderr.contains("59.94"), "{stderr}");
    assert!(!refused.join("demo_r.mcap").exists());
    // The reference's GoPro rate, stated: frame k at k / 59.94 s, said in the summary.
    let out = tmp.path().join("imported");
    let run = import_with(&folder, &out, &["--rate-hz", "59.94"]);
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert_eq!(
        run.status.code(),
        Some(0),
        "{stdout}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        stdout.contains("poses from raw_labels.json, stamped at 59.94 Hz (--rate-hz)"),
        "{stdout}"
    );
    let got = read_imported(&out.join("demo_r.mcap"));
    assert_eq!(got.stamps.len(), frames.len());
    for (k, stamp) in got.stamps.iter().enumerate() {
        assert_eq!(*stamp, (k as f64 * 1e9 / 59.94).round() as u64, "frame {k}");
    }
}
