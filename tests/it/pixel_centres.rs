//! Calibrations in the convention their sources write (OpenCV, ROS, Foxglove: pixel (i, j)'s
//! centre at (i, j)) against images rendered in that same convention, through the boundaries
//! where a calibration enters and leaves dmdflow (`schemas/conventions.md`, "Pixels"): a
//! `CameraCalibration` read by mcap-source, carried through decode's resize by pose-join and
//! written back by mcap-sink; an OpenCV fisheye calibration rectified by decode, from a log's
//! calibration and from decode's own `fisheye` parameter. Each feature found in the output
//! lies where dmdflow's camera projects it, within a twentieth of a pixel; each check also
//! measures how far the feature lies from where the calibration taken as it is (no
//! conversion) would put it, which must be the half pixel (or its share after resizing and
//! rectifying) the conversion is for, so that the checks can tell the two apart.

use std::path::Path;

use dmdflow::codecs::{CalibrationMsg, Message, PoseMsg, RawImageMsg};
use dmdflow::frame::{IntegerCentred, Intrinsics};
use dmdflow::geometry::fisheye::KannalaBrandt;
use dmdflow::graph;
use dmdflow::mcapio::{LogReader, LogWriter, ReadOptions};
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, run};
use nalgebra::{Isometry3, Point3, Vector3};

/// Peak grey level of a feature: high, for the centroids' precision, and below 255, so no
/// pixel clips and shifts one.
const PEAK: f64 = 250.0;

/// A pinhole image rendered in OpenCV's convention: pixel (i, j), its centre at (i, j), shows
/// a Gaussian blob of standard deviation `sigma_px` around each point's OpenCV projection
/// `u = fx x / z + cx`. Grey RGB8.
fn opencv_pinhole_render(k: &IntegerCentred, points: &[Point3<f64>], sigma_px: f64) -> Vec<u8> {
    let centres: Vec<[f64; 2]> = points
        .iter()
        .map(|p| [k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy])
        .collect();
    let mut rgb = Vec::with_capacity(k.width as usize * k.height as usize * 3);
    for j in 0..k.height {
        for i in 0..k.width {
            let value: f64 = centres
                .iter()
                .map(|[u, v]| {
                    let d2 = (f64::from(i) - u).powi(2) + (f64::from(j) - v).powi(2);
                    PEAK * (-d2 / (2.0 * sigma_px * sigma_px)).exp()
                })
                .sum();
            let grey = value.round().clamp(0.0, 255.0) as u8;
            rgb.extend([grey; 3]);
        }
    }
    rgb
}

/// A fisheye image rendered in OpenCV's convention: `cv_camera` holds the calibration's
/// numbers as OpenCV's `cv::fisheye` reads them, so unprojecting integer pixel coordinates
/// (i, j) with it is OpenCV's model of pixel (i, j)'s ray. Each direction shows as a blob,
/// Gaussian on the plane z = 1 with standard deviation `sigma`: so in a pinhole view of it
/// the blob is Gaussian around the direction's projection and its centroid lies exactly
/// there (a blob Gaussian in angle would sit up to 0.1 px outward at 27 degrees off axis).
fn opencv_fisheye_render(
    cv_camera: &KannalaBrandt,
    (width, height): (u32, u32),
    directions: &[Vector3<f64>],
    sigma: f64,
) -> Vec<u8> {
    let mut rgb = Vec::with_capacity(width as usize * height as usize * 3);
    for j in 0..height {
        for i in 0..width {
            let value: f64 = match cv_camera.unproject(f64::from(i), f64::from(j)) {
                Some(ray) => directions
                    .iter()
                    .map(|d| {
                        let d2 = (ray.x / ray.z - d.x / d.z).powi(2)
                            + (ray.y / ray.z - d.y / d.z).powi(2);
                        PEAK * (-d2 / (2.0 * sigma * sigma)).exp()
                    })
                    .sum(),
                None => 0.0,
            };
            let grey = value.round().clamp(0.0, 255.0) as u8;
            rgb.extend([grey; 3]);
        }
    }
    rgb
}

/// Writes a log of two identical raw images at 0 and 100 ms, a camera pose at each (the
/// identity: camera and world frames agree) and the calibration first, as a recorder would.
fn write_log(path: &Path, calibration: CalibrationMsg, rgb: &[u8]) {
    let (width, height) = (calibration.width, calibration.height);
    let mut w = LogWriter::create(path).unwrap();
    w.write(
        "/camera/calibration",
        &Message::Calibration(calibration),
        0,
        0,
    )
    .unwrap();
    for stamp in [0, 100_000_000] {
        let image = RawImageMsg {
            stamp_nanos: stamp,
            frame_id: "camera".into(),
            width,
            height,
            encoding: "rgb8".into(),
            is_bigendian: false,
            step: width * 3,
            data: rgb.to_vec(),
        };
        w.write("/camera/image", &Message::RawImage(image), stamp, stamp)
            .unwrap();
        let pose = PoseMsg::from_isometry(stamp, "world", &Isometry3::identity());
        w.write("/camera/pose", &Message::Pose(pose), stamp, stamp)
            .unwrap();
    }
    w.commit().unwrap();
}

/// Runs mcap-source, decode (with `decode_params`), pose-join (the log's calibration) and
/// mcap-sink (raw images) over `log`; returns the output's calibration message and its first
/// image (RGB8, with its size).
fn convert(
    dir: &Path,
    log: &Path,
    decode_params: &str,
    name: &str,
) -> (CalibrationMsg, (u32, u32, Vec<u8>)) {
    let out = dir.join(format!("{name}.mcap"));
    let text = format!(
        "[nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\n\
         [nodes.dec]\nop = \"decode\"\n{decode_params}\ninputs.raw = \"log.raw\"\n\
         [nodes.join]\nop = \"pose-join\"\nmax_gap_secs = 0.5\ninputs.images = \"dec.image\"\n\
         inputs.poses = \"log.poses\"\ninputs.calibration = \"log.calibration\"\n\
         [nodes.out]\nop = \"mcap-sink\"\npath = \"{}\"\nimage_encoding = \"raw\"\n\
         inputs.posed = \"join.posed\"\n",
        log.display(),
        out.display()
    );
    let g = graph::validate(
        "pixel_centres.toml",
        &text,
        Path::new("pixel_centres.toml"),
        &[],
    )
    .unwrap_or_else(|r| panic!("{r}"));
    let report = run(&g, RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    let (mut calibration, mut image) = (None, None);
    for m in LogReader::open(&out, &ReadOptions::default()).unwrap() {
        match m.unwrap().message.unwrap() {
            Message::Calibration(c) if calibration.is_none() => calibration = Some(c),
            Message::RawImage(r) if image.is_none() => {
                assert_eq!((r.encoding.as_str(), r.step), ("rgb8", r.width * 3));
                image = Some((r.width, r.height, r.data));
            }
            _ => {}
        }
    }
    (
        calibration.expect("mcap-sink writes the calibration"),
        image.expect("mcap-sink writes the images"),
    )
}

/// The intensity-weighted centroid, in dmdflow's pixel coordinates (pixel (i, j) covers
/// [i, i + 1) x [j, j + 1)), of the pixels within `radius` of `near`.
fn centroid((width, height, rgb): &(u32, u32, Vec<u8>), near: [f64; 2], radius: f64) -> [f64; 2] {
    let (mut sum, mut su, mut sv) = (0.0, 0.0, 0.0);
    for j in 0..*height {
        for i in 0..*width {
            let (u, v) = (f64::from(i) + 0.5, f64::from(j) + 0.5);
            if (u - near[0]).abs() > radius || (v - near[1]).abs() > radius {
                continue;
            }
            let w = f64::from(rgb[(j as usize * *width as usize + i as usize) * 3]);
            sum += w;
            su += w * u;
            sv += w * v;
        }
    }
    assert!(sum > 0.0, "no feature near {near:?}");
    [su / sum, sv / sum]
}

fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Where features may lie from dmdflow's projection of them: the blobs are sampled smoothly,
/// so their centroids land well within this (measured below 0.02 px).
const TOLERANCE_PX: f64 = 0.05;

/// An off-centre 640 x 480 pinhole calibration, as OpenCV would give it.
fn pinhole_calibration() -> IntegerCentred {
    IntegerCentred {
        fx: 500.0,
        fy: 480.0,
        cx: 311.25,
        cy: 247.625,
        width: 640,
        height: 480,
    }
}

/// Camera-frame points spread over the image (a grid of 3 x 3 on the plane z = 2).
fn pinhole_points() -> Vec<Point3<f64>> {
    let mut points = Vec::new();
    for y in [-0.6, 0.0, 0.6] {
        for x in [-0.9, 0.0, 0.9] {
            points.push(Point3::new(x, y, 2.0));
        }
    }
    points
}

/// The worst distance of the features in `image` from `k`'s projection of `points`, and the
/// nearest any lies to `naive`'s projection.
fn pinhole_errors(
    image: &(u32, u32, Vec<u8>),
    points: &[Point3<f64>],
    k: &Intrinsics,
    naive: &Intrinsics,
    radius: f64,
) -> (f64, f64) {
    let (mut worst, mut nearest_naive) = (0.0f64, f64::INFINITY);
    for p in points {
        let want = k.project(p).unwrap();
        let found = centroid(image, want, radius);
        worst = worst.max(distance(found, want));
        nearest_naive = nearest_naive.min(distance(found, naive.project(p).unwrap()));
    }
    (worst, nearest_naive)
}

#[test]
fn a_camera_calibration_goes_through_mcap_source_and_mcap_sink_unchanged_and_projects_onto_an_opencv_render()
 {
    let dir = tempfile::tempdir().unwrap();
    let cv = pinhole_calibration();
    let points = pinhole_points();
    let rgb = opencv_pinhole_render(&cv, &points, 3.0);
    let log = dir.path().join("pinhole.mcap");
    let given = CalibrationMsg::pinhole(0, "camera", &cv);
    write_log(&log, given.clone(), &rgb);

    let (written, image) = convert(dir.path(), &log, "", "out");
    // Read as ROS/Foxglove numbers, written back as them: the same numbers, bit for bit.
    assert_eq!(written.k, given.k, "K through mcap-source and mcap-sink");
    assert_eq!(written.p, given.p, "P through mcap-source and mcap-sink");
    assert_eq!((written.width, written.height), (640, 480));

    let k = Intrinsics::from_integer_centred(written.integer_centred());
    // The calibration used as it is written, pixel centres taken for ours.
    let naive = Intrinsics {
        cx: cv.cx,
        cy: cv.cy,
        ..k
    };
    let (worst, nearest_naive) = pinhole_errors(&image, &points, &k, &naive, 12.0);
    eprintln!(
        "pinhole, as recorded: features {worst:.4} px from the projection at worst; {nearest_naive:.4} px at best from the unconverted one"
    );
    assert!(worst < TOLERANCE_PX, "features {worst} px off");
    assert!(
        nearest_naive > 0.45,
        "the unconverted calibration is half a pixel off in x and y ({nearest_naive} px): the check must tell them apart"
    );
}

#[test]
fn a_camera_calibration_carried_through_a_resize_projects_onto_the_resized_opencv_render() {
    let dir = tempfile::tempdir().unwrap();
    let cv = pinhole_calibration();
    let points = pinhole_points();
    let rgb = opencv_pinhole_render(&cv, &points, 4.0);
    let log = dir.path().join("pinhole.mcap");
    write_log(&log, CalibrationMsg::pinhole(0, "camera", &cv), &rgb);

    let (written, image) = convert(dir.path(), &log, "resize = [320, 240]", "out");
    assert_eq!((image.0, image.1), (320, 240));
    // A resize scales distances from the top-left corner, half a pixel before OpenCV's
    // pixel 0: the principal point written is (c + 0.5) / 2 - 0.5, not c / 2.
    let out = written.integer_centred();
    assert_eq!(
        [out.fx, out.fy, out.cx, out.cy],
        [
            250.0,
            240.0,
            (311.25 + 0.5) / 2.0 - 0.5,
            (247.625 + 0.5) / 2.0 - 0.5
        ]
    );
    let k = Intrinsics::from_integer_centred(out);
    // Taken as it is and scaled, as a pipeline that ignored pixel centres would have done.
    let naive = Intrinsics {
        cx: cv.cx / 2.0,
        cy: cv.cy / 2.0,
        ..k
    };
    let (worst, nearest_naive) = pinhole_errors(&image, &points, &k, &naive, 8.0);
    eprintln!(
        "pinhole, resized to half: features {worst:.4} px from the projection at worst; {nearest_naive:.4} px at best from the unconverted one"
    );
    assert!(worst < TOLERANCE_PX, "features {worst} px off");
    assert!(
        nearest_naive > 0.2,
        "the unconverted calibration is a quarter pixel off in x and y after halving ({nearest_naive} px): the check must tell them apart"
    );
}

/// A 960 x 720 fisheye with the GoPro's coefficients (the reference's calibration) at three
/// times the rectified view's focal length, as the GoPro's 797 px is of the reference's
/// 262 px, and an off-centre principal point: OpenCV's numbers.
fn fisheye_calibration() -> ([f64; 4], [f64; 4], (u32, u32)) {
    (
        [786.0, 788.5, 479.25, 361.75],
        [-0.021_961_18, -0.018_959_72, 0.001_693_88, -0.000_168_07],
        (960, 720),
    )
}

#[test]
fn an_opencv_fisheye_calibration_rectifies_an_opencv_render_onto_the_rectified_camera() {
    let dir = tempfile::tempdir().unwrap();
    let ([fx, fy, cx, cy], d, size) = fisheye_calibration();
    // The calibration's numbers as OpenCV uses them, for the ground-truth render only.
    let cv_camera = KannalaBrandt {
        fx,
        fy,
        cx,
        cy,
        k: d,
    };
    // Directions spread over the rectified 69 degree view (up to about 27 degrees off axis).
    let mut directions = Vec::new();
    for y in [-0.4, 0.0, 0.4] {
        for x in [-0.4, 0.0, 0.4] {
            directions.push(Vector3::new(x, y, 1.0));
        }
    }
    let rgb = opencv_fisheye_render(&cv_camera, size, &directions, 0.012);
    let log = dir.path().join("fisheye.mcap");
    let mut calibration = CalibrationMsg::pinhole(
        0,
        "camera",
        &IntegerCentred {
            fx,
            fy,
            cx,
            cy,
            width: size.0,
            height: size.1,
        },
    );
    calibration.distortion_model = "kannala_brandt".into();
    calibration.d = d.to_vec();
    write_log(&log, calibration, &rgb);

    let inline = format!(
        "fisheye = {{ k = [{fx}, {fy}, {cx}, {cy}], d = [{}] }}",
        d.map(|v| v.to_string()).join(", ")
    );
    let from_log = format!("fisheye_calibration = \"{}\"", log.display());
    for (how, params) in [("calibration", from_log), ("parameter", inline)] {
        let (written, image) = convert(dir.path(), &log, &params, how);
        assert_eq!((image.0, image.1), (360, 360), "{how}");
        // The reference's rectified camera, written as the reference gives it to OpenCV.
        let out = written.integer_centred();
        assert_eq!((out.cx, out.cy), (180.0, 180.0), "{how}");
        let k = Intrinsics::from_integer_centred(out);
        let (mut worst, mut nearest_naive) = (0.0f64, f64::INFINITY);
        for dir in &directions {
            let want = k.project(&Point3::from(*dir)).unwrap();
            let found = centroid(&image, want, 12.0);
            worst = worst.max(distance(found, want));
            // Rectified with the calibration's principal point taken as ours: the output
            // pixel that samples the blob is the one whose ray lands half a fisheye pixel
            // after the blob's OpenCV position.
            let [u, v] = cv_camera.project(dir).unwrap();
            let ray = cv_camera.unproject(u + 0.5, v + 0.5).unwrap();
            let naive = k.project(&Point3::from(ray)).unwrap();
            nearest_naive = nearest_naive.min(distance(found, naive));
        }
        eprintln!(
            "fisheye from its {how}: features {worst:.4} px from the rectified projection at worst; {nearest_naive:.4} px at best from the unconverted one"
        );
        assert!(worst < TOLERANCE_PX, "{how}: features {worst} px off");
        // Half a fisheye pixel in x and y is a sixth of a rectified one at a third of the
        // focal length: 0.24 px across.
        assert!(
            nearest_naive > 0.15,
            "{how}: the unconverted calibration shifts the rectified view by about 0.24 px ({nearest_naive} px): the check must tell them apart"
        );
    }
}
