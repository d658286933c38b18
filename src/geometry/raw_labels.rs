//! The reference's `raw_labels.json`: each image's `world_from_camera` keyed by its file name,
//! a 4x4 matrix as four rows (OpenCV camera axes, the poses' own units; the convention, read
//! from the reference's code, is in `schemas/conventions.md`, "The reference's training
//! layout").

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Isometry3, Matrix3};
use serde_json::Value;

use super::isometry_from_rotation_matrix;
use super::trajectory::TrajectoryError;

/// How far the last row may be from `[0, 0, 0, 1]`: the reference writes it exactly (numpy's
/// `tolist()` of a homogeneous matrix), so anything more is a different kind of matrix.
const LAST_ROW_TOLERANCE: f64 = 1e-9;

/// Reads a `raw_labels.json`: image file name (`00012.jpg`) to `world_from_camera`. Every
/// entry is checked; the first wrong one is an error naming the file and its key.
pub fn read(path: &Path) -> Result<BTreeMap<String, Isometry3<f64>>, TrajectoryError> {
    let text = std::fs::read_to_string(path).map_err(|source| TrajectoryError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    parse(&text, path)
}

/// Parses the text of `path` (named in the errors).
pub fn parse(text: &str, path: &Path) -> Result<BTreeMap<String, Isometry3<f64>>, TrajectoryError> {
    let value: Value = serde_json::from_str(text).map_err(|e| TrajectoryError::Parse {
        path: path.to_path_buf(),
        line: e.line(),
        message: format!("not JSON: {e}"),
    })?;
    let Value::Object(entries) = value else {
        return Err(TrajectoryError::Parse {
            path: path.to_path_buf(),
            line: 1,
            message: format!(
                "expected an object of image file name to 4x4 pose (`{{\"00012.jpg\": [[...], [...], [...], [0, 0, 0, 1]]}}`), found {}",
                kind(&value)
            ),
        });
    };
    entries
        .iter()
        .map(|(key, m)| {
            let pose = pose(m).map_err(|message| TrajectoryError::Entry {
                path: path.to_path_buf(),
                key: key.clone(),
                message,
            })?;
            Ok((key.clone(), pose))
        })
        .collect()
}

/// One entry's matrix as a pose, or what is wrong with it.
fn pose(m: &Value) -> Result<Isometry3<f64>, String> {
    let rows = m.as_array().filter(|rows| rows.len() == 4).ok_or_else(|| {
        format!(
            "expected 4 rows of 4 numbers (world_from_camera, row by row), found {}",
            kind(m)
        )
    })?;
    let mut a = [[0.0f64; 4]; 4];
    for (r, row) in rows.iter().enumerate() {
        let values = row
            .as_array()
            .filter(|v| v.len() == 4)
            .ok_or_else(|| format!("row {r}: expected 4 numbers, found {}", kind(row)))?;
        for (c, v) in values.iter().enumerate() {
            a[r][c] = v
                .as_f64()
                .ok_or_else(|| format!("row {r}, column {c}: expected a number, found {v}"))?;
        }
    }
    let last = a[3];
    let expected = [0.0, 0.0, 0.0, 1.0];
    // serde_json reads only finite numbers, so a plain comparison is enough.
    if last
        .iter()
        .zip(expected)
        .any(|(v, e)| (v - e).abs() > LAST_ROW_TOLERANCE)
    {
        return Err(format!(
            "row 3 is {last:?}, expected [0, 0, 0, 1]: not a homogeneous rigid transform"
        ));
    }
    let r = Matrix3::new(
        a[0][0], a[0][1], a[0][2], a[1][0], a[1][1], a[1][2], a[2][0], a[2][1], a[2][2],
    );
    isometry_from_rotation_matrix(&r, [a[0][3], a[1][3], a[2][3]]).map_err(|e| e.to_string())
}

/// What a JSON value is, for messages: its kind and, for arrays, its length.
fn kind(v: &Value) -> String {
    match v {
        Value::Null => "null".to_owned(),
        Value::Bool(b) => format!("the boolean {b}"),
        Value::Number(n) => format!("the number {n}"),
        Value::String(s) => format!("the string {s:?}"),
        Value::Array(a) => format!("a list of {}", a.len()),
        Value::Object(_) => "an object".to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::{Point3, UnitQuaternion, Vector3};

    fn error(text: &str) -> String {
        parse(text, Path::new("traj/raw_labels.json"))
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn rows_are_world_from_camera_with_the_translation_in_the_last_column() {
        // A camera at (1, 2, 3) turned 90 degrees about z, as the reference's README example
        // is laid out: rotation and translation in the first three rows, then [0, 0, 0, 1].
        let text = r#"{"00012.jpg": [[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]],
                       "00013.jpg": [[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}"#;
        let labels = parse(text, Path::new("raw_labels.json")).unwrap();
        assert_eq!(
            labels.keys().collect::<Vec<_>>(),
            vec!["00012.jpg", "00013.jpg"]
        );
        let pose = labels["00012.jpg"];
        assert_relative_eq!(pose * Point3::origin(), Point3::new(1.0, 2.0, 3.0));
        let want = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
        assert!(pose.rotation.angle_to(&want) < 1e-12);
    }

    #[test]
    fn every_kind_of_bad_entry_is_named_by_file_and_key() {
        let cases = [
            (
                r#"{"00001.jpg": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]}"#,
                "key `00001.jpg`: expected 4 rows of 4 numbers (world_from_camera, row by row), found a list of 3",
            ),
            (
                r#"{"00001.jpg": [[1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}"#,
                "key `00001.jpg`: row 0: expected 4 numbers, found a list of 3",
            ),
            (
                r#"{"00002.jpg": [[1, 0, 0, "x"], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}"#,
                "key `00002.jpg`: row 0, column 3: expected a number, found \"x\"",
            ),
            (
                r#"{"00003.jpg": {"t": [0, 0, 0]}}"#,
                "key `00003.jpg`: expected 4 rows of 4 numbers (world_from_camera, row by row), found an object",
            ),
            (
                r#"{"00004.jpg": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]}"#,
                "key `00004.jpg`: row 3 is [0.0, 0.0, 1.0, 1.0], expected [0, 0, 0, 1]",
            ),
            (
                r#"{"00005.jpg": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}"#,
                "key `00005.jpg`: not a rigid transform: the rotation part is off a rotation",
            ),
            (
                r#"{"00006.jpg": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]}"#,
                "det R = -1.000000",
            ),
            (
                r#"[[1, 0, 0, 0]]"#,
                "traj/raw_labels.json:1: expected an object of image file name to 4x4 pose",
            ),
            (
                "{\"00001.jpg\": [[1, 0, 0, NaN]]}",
                "traj/raw_labels.json:1: not JSON",
            ),
        ];
        for (text, want) in cases {
            let e = error(text);
            assert!(e.contains(want), "{text}\n  gave: {e}\n  want: {want}");
            assert!(e.starts_with("traj/raw_labels.json"), "{e}");
        }
    }
}
