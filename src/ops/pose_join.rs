//! `pose-join`: gives every image its camera pose `world_from_camera` and intrinsics, from a
//! pose stream (interpolated between the two bracketing poses) or from a trajectory file,
//! with intrinsics from a calibration stream or from parameters. Online (the arm's poses from
//! `dmdflow franka`), poses are kept for `history_secs`, and an image whose poses have gone
//! stale is refused rather than waited for; each image's pose also goes out alone, for the
//! action guard.

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::sync::Arc;

use nalgebra::Isometry3;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::frame::{
    ArmAtFrame, ArmReading, Calibration, DepthImage, Frame, FrameKind, Image, IntegerCentred,
    Intrinsics, PixelMap, Pose, PosedImage,
};
use crate::geometry::interpolate;
use crate::geometry::trajectory::{self, TrajectoryFormat};
use crate::operator::{
    BoxError, Built, NodeContext, Operator, OperatorKind, ParamProblem, PortSpec, UnknownPort,
};
use crate::transport::Emitter;

pub struct PoseJoin;

/// Intrinsics given as parameters, in pixels of the recorded images (before any crop or
/// resize by `decode`, which pose-join carries them through), as OpenCV calibrates them:
/// pixel centres at integers (`cx = (width - 1) / 2` for a centred principal point).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct IntrinsicsParams {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl IntrinsicsParams {
    /// The camera in our pixel coordinates (the parameters are integer-centred, as OpenCV's);
    /// the size comes from the images.
    fn to_intrinsics(self) -> Intrinsics {
        Intrinsics::from_integer_centred(IntegerCentred {
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
            width: 0,
            height: 0,
        })
    }
}

/// How trajectory-file poses are matched to images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum MatchBy {
    /// The image's sequence number equals the pose's frame index (ORB-SLAM3, COLMAP).
    Index,
    /// Interpolated at the image's timestamp (TUM, ORB-SLAM3).
    Time,
}

/// Parameters of `pose-join`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseJoinConfig {
    /// A trajectory file instead of the `poses` input (relative to the graph file's folder).
    #[serde(default)]
    pub trajectory: Option<PathBuf>,
    /// The trajectory's format; guessed from its name when omitted (*.csv: orb-slam-csv,
    /// images.txt: colmap, else tum).
    #[serde(default)]
    pub trajectory_format: Option<TrajectoryFormat>,
    /// How trajectory poses are matched to images; by default index for orb-slam-csv and
    /// colmap, time for tum.
    #[serde(default)]
    pub match_by: Option<MatchBy>,
    /// Largest time between the two poses bracketing an image; wider gaps drop the image
    /// (counted).
    #[serde(default = "default_max_gap")]
    pub max_gap_secs: f64,
    /// Intrinsics, when there is no `calibration` input.
    #[serde(default)]
    pub intrinsics: Option<IntrinsicsParams>,
    /// A `gripper_state.json` beside the images (the reference layout): the gripper state per
    /// frame (0 open, 1 closed, -1 closing, -2 opening), keyed by image file name as the
    /// reference writes it (`"00012.jpg": 0`), by frame index, or as an array; matched to the
    /// image's sequence, so use it with image folders. Or an MCAP log (`*.mcap`, usually the
    /// one being read) whose `/gripper` topic gives the state per image stamp (as `dmdflow
    /// import` writes it, matched there by original frame number, lost frames included; a log
    /// without that topic has no states). Frames in a negative (moving) state stay in the
    /// trajectory; `perturb-sample` synthesizes no views of them.
    #[serde(default)]
    pub gripper_states: Option<PathBuf>,
    /// Online: poses are kept this long behind the newest one; an image older than that is
    /// refused (`older-than-history`). An image still without a later pose `max_gap_secs`
    /// after it was captured (wall clock) is refused too (`stale-poses`): the arm's poses
    /// stopped.
    #[serde(default = "default_history")]
    pub history_secs: f64,
    /// With the `depth` input: the largest time between an image and the depth frame joined
    /// to it (the nearest by stamp). An image with none that near is dropped and counted
    /// (`no-depth`), as one without a pose is.
    #[serde(default = "default_depth_offset")]
    pub depth_max_offset_secs: f64,
    /// With `depth_calibration`: the depth camera's pose in the colour camera
    /// (`colour_from_depth`, OpenCV axes, metres), for registering depth to the colour camera;
    /// the identity when omitted (a depth camera at the colour camera's centre).
    #[serde(default)]
    pub colour_from_depth: Option<ExtrinsicParams>,
    /// A depth image whose median reading is further than this (metres) is refused with an
    /// error: most likely `mcap-source`'s `depth_scale` does not fit the recording (a wrist
    /// camera sees its scene within a metre or two).
    #[serde(default = "default_max_median_depth")]
    pub max_median_depth_m: f64,
}

/// A rigid transform given as parameters: translation (metres) and a unit quaternion.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ExtrinsicParams {
    pub translation: [f64; 3],
    /// (x, y, z, w), as ROS and Foxglove write it.
    pub rotation_xyzw: [f64; 4],
}

fn default_depth_offset() -> f64 {
    0.02
}

fn default_max_median_depth() -> f64 {
    20.0
}

fn default_history() -> f64 {
    2.0
}

fn default_max_gap() -> f64 {
    0.1
}

const IMAGES: usize = 0;
const POSES: usize = 1;
const CALIBRATION: usize = 2;
const DEPTH: usize = 3;
const DEPTH_CALIBRATION: usize = 4;
/// Output ports.
const POSED: usize = 0;
const POSES_OUT: usize = 1;
/// How often an online pose-join looks for images whose poses went stale.
const STALE_CHECK: std::time::Duration = std::time::Duration::from_millis(10);

impl OperatorKind for PoseJoin {
    type Config = PoseJoinConfig;
    const NAME: &'static str = "pose-join";
    const SUMMARY: &'static str = "Gives every image its camera pose (interpolated) and intrinsics, from a pose stream or a trajectory file.";
    const INPUTS: &'static [PortSpec] = &[
        PortSpec::input("images", FrameKind::Image, "decoded images"),
        PortSpec::optional_input(
            "poses",
            FrameKind::Pose,
            "camera poses world_from_camera, in time order",
        ),
        PortSpec::optional_input(
            "calibration",
            FrameKind::Calibration,
            "camera intrinsics (the first one is used)",
        ),
        PortSpec::optional_input(
            "depth",
            FrameKind::Depth,
            "depth images in time order, joined to images by stamp; registered and carried through decode's crop and resize (nearest)",
        ),
        PortSpec::optional_input(
            "depth_calibration",
            FrameKind::Calibration,
            "the depth camera's intrinsics where depth is not aligned to the colour camera (the first one is used)",
        ),
    ];
    const OUTPUTS: &'static [PortSpec] = &[
        PortSpec::output(
            "posed",
            FrameKind::PosedImage,
            "images with pose and intrinsics",
        ),
        PortSpec::output(
            "poses",
            FrameKind::Pose,
            "each image's pose alone, stamped as the image (for action-guard)",
        ),
    ];

    fn check(config: &Self::Config, ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        if !(config.history_secs.is_finite() && config.history_secs > 0.0) {
            problems.push(ParamProblem::new(
                "history_secs",
                "must be a finite number > 0",
            ));
        }
        if !(config.max_gap_secs.is_finite() && config.max_gap_secs > 0.0) {
            problems.push(ParamProblem::new(
                "max_gap_secs",
                "must be a finite number > 0",
            ));
        }
        if let Some(i) = &config.intrinsics
            && !(i.fx > 0.0 && i.fy > 0.0 && i.cx.is_finite() && i.cy.is_finite())
        {
            problems.push(ParamProblem::new(
                "intrinsics",
                "fx and fy must be > 0, cx and cy finite",
            ));
        }
        match (&config.trajectory, ctx.is_connected("poses")) {
            (Some(_), true) => problems.push(ParamProblem::new(
                "trajectory",
                "give poses either as a trajectory file or on the `poses` input, not both",
            )),
            (None, false) => problems.push(ParamProblem {
                param: None,
                message: "no poses: connect the `poses` input or give a `trajectory` file".into(),
            }),
            _ => {}
        }
        match (&config.intrinsics, ctx.is_connected("calibration")) {
            (Some(_), true) => problems.push(ParamProblem::new(
                "intrinsics",
                "give intrinsics either as a parameter or on the `calibration` input, not both",
            )),
            (None, false) => problems.push(ParamProblem {
                param: None,
                message: "no intrinsics: connect the `calibration` input or give `intrinsics`"
                    .into(),
            }),
            _ => {}
        }
        problems.extend(check_depth(config, ctx));
        if let Some(path) = &config.gripper_states
            && let Err(e) = load_gripper_states(&ctx.resolve(path))
        {
            problems.push(ParamProblem::new("gripper_states", e.to_string()));
        }
        if let Some(path) = &config.trajectory {
            let path = ctx.resolve(path);
            let format = config
                .trajectory_format
                .unwrap_or_else(|| TrajectoryFormat::from_path(&path));
            if let Err(e) = trajectory::read(&path, format) {
                problems.push(ParamProblem::new("trajectory", e.to_string()));
            }
            if format == TrajectoryFormat::Colmap && config.match_by == Some(MatchBy::Time) {
                problems.push(ParamProblem::new(
                    "match_by",
                    "COLMAP poses have no times; use \"index\"",
                ));
            }
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        let mut poses = PoseTable::default();
        let mut match_by = MatchBy::Time;
        if let Some(path) = &config.trajectory {
            let path = ctx.resolve(path);
            let format = config
                .trajectory_format
                .unwrap_or_else(|| TrajectoryFormat::from_path(&path));
            match_by = config.match_by.unwrap_or(match format {
                TrajectoryFormat::Tum => MatchBy::Time,
                TrajectoryFormat::OrbSlamCsv | TrajectoryFormat::Colmap => MatchBy::Index,
            });
            let trajectory = trajectory::read(&path, format)?;
            for p in trajectory.poses {
                if let Some(i) = p.frame_index {
                    poses.by_index.insert(i, p.world_from_camera);
                }
                if let Some(t) = p.stamp_nanos {
                    poses.by_time.push_back((t, p.world_from_camera, None));
                }
            }
            poses.ended = true;
        }
        let gripper = match &config.gripper_states {
            Some(path) => load_gripper_states(&ctx.resolve(path))?,
            None => GripperStates::None,
        };
        Ok(Built::Operator(Box::new(PoseJoinOperator {
            gripper,
            max_gap_nanos: (config.max_gap_secs * 1e9) as u64,
            match_by,
            intrinsics: config.intrinsics.map(IntrinsicsParams::to_intrinsics),
            calibration: None,
            calibration_ended: config.intrinsics.is_some(),
            poses,
            pending: VecDeque::new(),
            online: ctx.mode == crate::operator::Mode::Online,
            history_nanos: (config.history_secs * 1e9) as u64,
            depth: DepthJoin::new(&config, ctx)?,
        })))
    }
}

/// The depth parameters' own checks, and the inputs they need.
fn check_depth(config: &PoseJoinConfig, ctx: &NodeContext) -> Vec<ParamProblem> {
    let mut problems = Vec::new();
    if !(config.depth_max_offset_secs.is_finite() && config.depth_max_offset_secs >= 0.0) {
        problems.push(ParamProblem::new(
            "depth_max_offset_secs",
            "must be a finite number >= 0",
        ));
    }
    if !(config.max_median_depth_m.is_finite() && config.max_median_depth_m > 0.0) {
        problems.push(ParamProblem::new(
            "max_median_depth_m",
            "must be a finite number > 0",
        ));
    }
    if ctx.is_connected("depth_calibration") && !ctx.is_connected("depth") {
        problems.push(ParamProblem {
            param: None,
            message: "`depth_calibration` is connected but `depth` is not".into(),
        });
    }
    if let Some(e) = &config.colour_from_depth {
        if !ctx.is_connected("depth_calibration") {
            problems.push(ParamProblem::new(
                "colour_from_depth",
                "registering depth needs the depth camera's intrinsics: connect `depth_calibration`",
            ));
        }
        if colour_from_depth(e).is_none() {
            problems.push(ParamProblem::new(
                "colour_from_depth",
                "needs a finite translation and a non-zero, finite quaternion",
            ));
        }
    }
    problems
}

fn colour_from_depth(e: &ExtrinsicParams) -> Option<Isometry3<f64>> {
    crate::geometry::isometry_from_xyz_quat_xyzw(e.translation, e.rotation_xyzw)
}

/// Gripper states, keyed by what their source knows of a frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum GripperStates {
    #[default]
    None,
    /// By frame index (the image's sequence in its topic): `gripper_state.json`.
    ByFrame(BTreeMap<u64, f64>),
    /// By image stamp: the `/gripper` topic of an MCAP log.
    ByStamp(BTreeMap<u64, f64>),
}

impl GripperStates {
    fn of(&self, origin: &crate::frame::FrameOrigin) -> Option<f64> {
        match self {
            GripperStates::None => None,
            GripperStates::ByFrame(m) => m.get(&origin.sequence).copied(),
            GripperStates::ByStamp(m) => m.get(&origin.stamp_nanos).copied(),
        }
    }
}

/// Why gripper states could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum GripperStatesError {
    #[error(transparent)]
    File(#[from] crate::codecs::gripper::GripperFileError),
    /// Boxed: the MCAP error is large.
    #[error(transparent)]
    Log(Box<crate::mcapio::McapIoError>),
    #[error("{}: topic {topic}: message at log time {log_time_nanos} ns: {detail}", path.display())]
    Message {
        path: PathBuf,
        topic: &'static str,
        log_time_nanos: u64,
        detail: String,
    },
}

/// Reads gripper states from a `gripper_state.json` or from an MCAP log's `/gripper` topic.
pub fn load_gripper_states(path: &std::path::Path) -> Result<GripperStates, GripperStatesError> {
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("mcap"))
    {
        use crate::codecs::gripper::{GRIPPER_TOPIC, GripperStateMsg};
        let messages = crate::mcapio::read_raw_topic(path, GRIPPER_TOPIC)
            .map_err(|e| GripperStatesError::Log(Box::new(e)))?;
        let mut states = BTreeMap::new();
        for (log_time, data) in messages {
            let m =
                GripperStateMsg::decode(&data).map_err(|detail| GripperStatesError::Message {
                    path: path.to_path_buf(),
                    topic: GRIPPER_TOPIC,
                    log_time_nanos: log_time,
                    detail: detail.to_string(),
                })?;
            states.insert(m.stamp_nanos, f64::from(m.state));
        }
        return Ok(GripperStates::ByStamp(states));
    }
    Ok(crate::codecs::gripper::read_gripper_states(path).map(GripperStates::ByFrame)?)
}

#[derive(Debug, thiserror::Error)]
pub enum PoseJoinError {
    #[error(
        "pose at {stamp_nanos} ns (topic {topic}) arrived after one at {latest_nanos} ns: poses must come in time order"
    )]
    OutOfOrder {
        topic: String,
        stamp_nanos: u64,
        latest_nanos: u64,
    },
    #[error(
        "no intrinsics for {log} topic {topic}: no calibration message arrived and the node has no `intrinsics` parameter"
    )]
    NoIntrinsics { log: String, topic: String },
    #[error(
        "depth at {stamp_nanos} ns (topic {topic}) arrived after one at {latest_nanos} ns: depth must come in time order"
    )]
    DepthOutOfOrder {
        topic: String,
        stamp_nanos: u64,
        latest_nanos: u64,
    },
    #[error(
        "node `{node}`: {log} frame {sequence} (topic {topic}, {stamp_nanos} ns) with depth from topic {depth_topic} at {depth_stamp_nanos} ns: {detail}"
    )]
    Depth {
        node: String,
        log: Arc<str>,
        sequence: u64,
        topic: Arc<str>,
        stamp_nanos: u64,
        depth_topic: Arc<str>,
        depth_stamp_nanos: u64,
        /// Boxed: it keeps every `Result` of this error small.
        detail: Box<DepthProblem>,
    },
}

/// Why depth cannot go with an image (an error: every frame of the log would meet it).
#[derive(Debug, thiserror::Error)]
pub enum DepthProblem {
    #[error(transparent)]
    Map(#[from] crate::frame::depth::DepthMapError),
    #[error(
        "the depth image is {depth_w}x{depth_h} and the colour camera {colour_w}x{colour_h}: depth that is not aligned to the colour camera needs the depth camera's calibration (mcap-source's depth_calibration_topic into `depth_calibration`) to be registered"
    )]
    SizeMismatch {
        depth_w: u32,
        depth_h: u32,
        colour_w: u32,
        colour_h: u32,
    },
    #[error(
        "its median reading is {median_m} m, above max_median_depth_m = {max_m} m: is mcap-source's depth_scale right for this recording (0.001 for millimetres)?"
    )]
    Implausible { median_m: f32, max_m: f64 },
    #[error("no depth calibration arrived on `depth_calibration`")]
    NoDepthCalibration,
    #[error(
        "registering depth needs the colour camera's size, which the `intrinsics` parameter does not give once decode has cropped or resized: connect the colour calibration"
    )]
    NoColourSize,
    #[error(
        "depth with a rectified fisheye colour image is not supported: rectify the depth as well, or join depth to a pinhole camera"
    )]
    Fisheye,
}

#[derive(Default)]
struct PoseTable {
    /// Stamp, pose and what the arm said with it (poses from `dmdflow franka`).
    by_time: VecDeque<(u64, Isometry3<f64>, Option<ArmReading>)>,
    by_index: BTreeMap<u64, Isometry3<f64>>,
    /// No more poses will come (the input ended, or they came from a file).
    ended: bool,
    /// Online, poses older than the history were forgotten: an image before the first kept
    /// one is older than the history, not before the stream.
    trimmed: bool,
}

/// What the pose table says about an image time.
enum Lookup {
    Found(Isometry3<f64>, Option<ArmAtFrame>),
    /// A later pose may still bracket it.
    Wait,
    /// Captured before the pose stream began: online, not data loss (the stream starts at
    /// its first pose), filtered and counted.
    BeforeFirstPose,
    /// Online, the pose stream ended (the run was stopped) within `max_gap_secs` after the
    /// last pose and before a later one came: the recording's tail, as the images before the
    /// first pose are its head, filtered and counted. An image further after the last pose
    /// is loss (`no-pose`): the arm's stream stopped while the camera went on.
    AfterLastPose,
    Missing(&'static str, String),
}

impl PoseTable {
    /// `online`: the poses are live, so an image before the first is before the stream began.
    fn at_time(&self, stamp: u64, max_gap: u64, online: bool) -> Lookup {
        let after = self.by_time.partition_point(|(t, ..)| *t < stamp);
        match (
            after.checked_sub(1).and_then(|i| self.by_time.get(i)),
            self.by_time.get(after),
        ) {
            (_, Some((t, pose, arm))) if *t == stamp => {
                Lookup::Found(*pose, arm_between(arm.as_ref(), arm.as_ref(), 0.0))
            }
            (Some((t0, p0, a0)), Some((t1, p1, a1))) => {
                if t1 - t0 > max_gap {
                    Lookup::Missing(
                        "pose-gap",
                        format!(
                            "poses at {t0} and {t1} ns are {} ms apart",
                            (t1 - t0) / 1_000_000
                        ),
                    )
                } else {
                    let f = (stamp - t0) as f64 / (t1 - t0) as f64;
                    Lookup::Found(
                        interpolate(p0, p1, f),
                        arm_between(a0.as_ref(), a1.as_ref(), f),
                    )
                }
            }
            (_, None) if !self.ended => Lookup::Wait,
            (None, Some((t0, ..))) if self.trimmed => Lookup::Missing(
                "older-than-history",
                format!("before the pose history, which starts at {t0} ns"),
            ),
            (None, _) if online => Lookup::BeforeFirstPose,
            (None, _) => Lookup::Missing("no-pose", "before the first pose".to_owned()),
            (Some((t0, ..)), None) if online && stamp - t0 <= max_gap => Lookup::AfterLastPose,
            (Some((t0, ..)), None) => {
                Lookup::Missing("no-pose", format!("after the last pose at {t0} ns"))
            }
        }
    }

    /// Forgets poses no image from now on can need (all before `stamp` but the last).
    fn prune_before(&mut self, stamp: u64) {
        let keep_from = self
            .by_time
            .partition_point(|(t, ..)| *t < stamp)
            .saturating_sub(1);
        self.by_time.drain(..keep_from);
    }
}

/// The arm between two bracketing poses' readings, `f` of the way from the first: the
/// extrinsics of the first (they do not change within a run), the gripper width interpolated
/// where both poses had one.
fn arm_between(a0: Option<&ArmReading>, a1: Option<&ArmReading>, f: f64) -> Option<ArmAtFrame> {
    let first = a0.or(a1)?;
    let gripper_width_m = match (a0.and_then(|a| a.gripper), a1.and_then(|a| a.gripper)) {
        (Some(g0), Some(g1)) => Some(g0.width_m + (g1.width_m - g0.width_m) * f),
        (g0, g1) => g0.or(g1).map(|g| g.width_m),
    };
    Some(ArmAtFrame {
        ee_from_camera: first.ee_from_camera,
        gripper_width_m,
    })
}

impl PoseTable {
    /// The gripper state the arm reported with the pose nearest `stamp` (a state is discrete:
    /// not interpolated).
    fn gripper_state_near(&self, stamp: u64) -> Option<i8> {
        let after = self.by_time.partition_point(|(t, ..)| *t < stamp);
        let candidates = [after.checked_sub(1), Some(after)];
        candidates
            .into_iter()
            .flatten()
            .filter_map(|i| self.by_time.get(i))
            .min_by_key(|(t, ..)| t.abs_diff(stamp))
            .and_then(|(_, _, arm)| arm.and_then(|a| a.gripper).map(|g| g.state))
    }
}

struct PoseJoinOperator {
    /// From `gripper_states`.
    gripper: GripperStates,
    max_gap_nanos: u64,
    match_by: MatchBy,
    /// From the `intrinsics` parameter, in our pixel coordinates; size 0 (the images give it).
    intrinsics: Option<Intrinsics>,
    calibration: Option<Arc<Calibration>>,
    /// No calibration will come (or intrinsics are parameters).
    calibration_ended: bool,
    poses: PoseTable,
    /// Images waiting for a bracketing pose or for intrinsics, in arrival order.
    pending: VecDeque<Arc<Image>>,
    /// Live poses: keep `history_nanos` of them, refuse images whose poses went stale.
    online: bool,
    history_nanos: u64,
    /// The depth stream and how it joins, where the `depth` input is connected.
    depth: Option<DepthJoin>,
}

/// Depth frames waiting to be joined to images, and how they become an image's depth.
struct DepthJoin {
    node: String,
    frames: VecDeque<Arc<DepthImage>>,
    /// No more depth frames will come.
    ended: bool,
    max_offset_nanos: u64,
    max_median_m: f64,
    /// Where the depth camera has its own calibration: it (once arrived), whether it can still
    /// come, and the depth camera's pose in the colour camera.
    calibrated: bool,
    calibration: Option<Arc<Calibration>>,
    calibration_ended: bool,
    colour_from_depth: Isometry3<f64>,
}

/// What becomes of an image's depth.
enum DepthStep {
    /// The node joins no depth.
    NotJoined,
    Joined(DepthImage),
    Wait,
    Skip(&'static str, String),
}

/// What the depth stream says about an image's stamp.
enum DepthLookup {
    Found(Arc<DepthImage>),
    Wait,
    Missing(String),
}

impl DepthJoin {
    fn new(config: &PoseJoinConfig, ctx: &NodeContext) -> Result<Option<DepthJoin>, BoxError> {
        if !ctx.is_connected("depth") {
            return Ok(None);
        }
        let calibrated = ctx.is_connected("depth_calibration");
        let colour_from_depth = match &config.colour_from_depth {
            // Invariant: check() refused extrinsics that make no transform.
            Some(e) => colour_from_depth(e).ok_or("colour_from_depth is not a transform")?,
            None => Isometry3::identity(),
        };
        Ok(Some(DepthJoin {
            node: ctx.node.clone(),
            frames: VecDeque::new(),
            ended: false,
            max_offset_nanos: (config.depth_max_offset_secs * 1e9) as u64,
            max_median_m: config.max_median_depth_m,
            calibrated,
            calibration: None,
            calibration_ended: !calibrated,
            colour_from_depth,
        }))
    }

    fn add(&mut self, depth: Arc<DepthImage>) -> Result<(), PoseJoinError> {
        let stamp = depth.origin.stamp_nanos;
        if let Some(latest) = self.frames.back()
            && stamp < latest.origin.stamp_nanos
        {
            return Err(PoseJoinError::DepthOutOfOrder {
                topic: depth.origin.topic.to_string(),
                stamp_nanos: stamp,
                latest_nanos: latest.origin.stamp_nanos,
            });
        }
        self.frames.push_back(depth);
        Ok(())
    }

    /// The depth frame nearest `stamp` within the offset, once no nearer one can come (a
    /// later frame past the window has arrived, or the stream ended); the earlier on a tie.
    fn lookup(&self, stamp: u64) -> DepthLookup {
        let window_end = stamp.saturating_add(self.max_offset_nanos);
        let settled = self.ended
            || self
                .frames
                .back()
                .is_some_and(|d| d.origin.stamp_nanos > window_end);
        if !settled {
            return DepthLookup::Wait;
        }
        let nearest = self
            .frames
            .iter()
            .filter(|d| d.origin.stamp_nanos.abs_diff(stamp) <= self.max_offset_nanos)
            .min_by_key(|d| d.origin.stamp_nanos.abs_diff(stamp));
        match nearest {
            Some(d) => DepthLookup::Found(d.clone()),
            None => {
                let near = |d: Option<&Arc<DepthImage>>| {
                    d.map_or("none".to_owned(), |d| {
                        format!("{} ns", d.origin.stamp_nanos)
                    })
                };
                let after = self
                    .frames
                    .partition_point(|d| d.origin.stamp_nanos < stamp);
                DepthLookup::Missing(format!(
                    "no depth within {} ms (nearest before: {}, after: {})",
                    self.max_offset_nanos as f64 / 1e6,
                    near(after.checked_sub(1).and_then(|i| self.frames.get(i))),
                    near(self.frames.get(after)),
                ))
            }
        }
    }

    /// Forgets depth frames no image from `stamp` on can be joined to.
    fn prune_before(&mut self, stamp: u64) {
        let oldest = stamp.saturating_sub(self.max_offset_nanos);
        while self
            .frames
            .front()
            .is_some_and(|d| d.origin.stamp_nanos < oldest)
        {
            self.frames.pop_front();
        }
    }

    /// The depth of `image` (recorded colour camera `recorded`, None for a rectified fisheye
    /// image) in its pixels: registered to the colour camera where the depth camera has its
    /// own calibration, passed through where it is aligned, then resampled through decode's
    /// crop and resize. `Ok(Err(why))` is a frame to skip (no readings), `Err` a problem
    /// every frame would meet.
    fn depth_for(
        &self,
        image: &Image,
        recorded: Option<Intrinsics>,
        depth: &DepthImage,
    ) -> Result<Result<DepthImage, String>, DepthProblem> {
        let recorded = recorded.ok_or(DepthProblem::Fisheye)?;
        let colour_size = match (recorded.width, recorded.height) {
            (0, _) | (_, 0) if image.from_recorded == PixelMap::IDENTITY => {
                Some((image.width, image.height))
            }
            (0, _) | (_, 0) => None,
            size => Some(size),
        };
        let aligned = if self.calibrated {
            let depth_k = self
                .calibration
                .as_ref()
                .ok_or(DepthProblem::NoDepthCalibration)?
                .intrinsics;
            let (width, height) = colour_size.ok_or(DepthProblem::NoColourSize)?;
            let colour_k = Intrinsics {
                width,
                height,
                ..recorded
            };
            if depth_k == colour_k && self.colour_from_depth == Isometry3::identity() {
                depth.clone()
            } else {
                depth.registered(&depth_k, &colour_k, &self.colour_from_depth)?
            }
        } else {
            if let Some((colour_w, colour_h)) = colour_size
                && (colour_w, colour_h) != (depth.width, depth.height)
            {
                return Err(DepthProblem::SizeMismatch {
                    depth_w: depth.width,
                    depth_h: depth.height,
                    colour_w,
                    colour_h,
                });
            }
            depth.clone()
        };
        let resampled = aligned.resampled(image.from_recorded, image.width, image.height)?;
        let readings = resampled.readings();
        let Some(median_m) = readings.median_m else {
            return Ok(Err(format!(
                "its {}x{} depth (topic {}, {} ns) holds no reading (all 0, NaN or out of the colour camera's view)",
                resampled.width, resampled.height, depth.origin.topic, depth.origin.stamp_nanos
            )));
        };
        if f64::from(median_m) > self.max_median_m {
            return Err(DepthProblem::Implausible {
                median_m,
                max_m: self.max_median_m,
            });
        }
        Ok(Ok(resampled))
    }
}

impl PoseJoinOperator {
    /// Intrinsics for this image's pixels: the recorded camera carried through decode's crop
    /// and resize.
    fn intrinsics_for(&self, image: &Image) -> Option<Intrinsics> {
        // A rectified fisheye image is a pinhole view of decode's making: its camera, not the
        // recorded (fisheye) calibration, is what crops and resizes carry on from.
        if let Some(rectified) = image.rectified_to {
            return Some(
                image
                    .from_recorded
                    .apply(&rectified, image.width, image.height),
            );
        }
        let recorded = match self.intrinsics {
            Some(k) => k,
            None => self.calibration.as_ref()?.intrinsics,
        };
        Some(
            image
                .from_recorded
                .apply(&recorded, image.width, image.height),
        )
    }

    /// The recorded camera's intrinsics (the parameter's have size 0: the images give it).
    fn recorded_intrinsics(&self) -> Option<Intrinsics> {
        match self.intrinsics {
            Some(k) => Some(k),
            None => self.calibration.as_ref().map(|c| c.intrinsics),
        }
    }

    /// Drops the oldest waiting image, counted as a skip for `reason` with its facts.
    fn skip_front(&mut self, out: &mut Emitter, reason: &'static str, why: String) {
        // Called only once the front image has been looked at: the queue is not empty.
        let Some(image) = self.pending.pop_front() else {
            return;
        };
        out.skip(reason, || {
            format!(
                "{} frame {} (topic {}, {} ns): {why}",
                image.origin.log,
                image.origin.sequence,
                image.origin.topic,
                image.origin.stamp_nanos
            )
        });
    }

    /// What the depth stream gives `image` now (its pose and intrinsics found).
    fn depth_of(&self, image: &Image) -> Result<DepthStep, PoseJoinError> {
        let Some(join) = &self.depth else {
            return Ok(DepthStep::NotJoined);
        };
        if join.calibration.is_none() && !join.calibration_ended {
            return Ok(DepthStep::Wait);
        }
        let stamp = image.origin.stamp_nanos;
        let found = match join.lookup(stamp) {
            DepthLookup::Found(d) => d,
            DepthLookup::Missing(why) => return Ok(DepthStep::Skip("no-depth", why)),
            DepthLookup::Wait => {
                let waited = crate::clock::wall_clock_nanos().saturating_sub(stamp);
                if self.online && waited > self.max_gap_nanos + join.max_offset_nanos {
                    return Ok(DepthStep::Skip(
                        "stale-depth",
                        format!("no depth after it {} ms after capture", waited / 1_000_000),
                    ));
                }
                return Ok(DepthStep::Wait);
            }
        };
        // A rectified fisheye image's camera is decode's, not the recorded one.
        let recorded = match image.rectified_to {
            Some(_) => None,
            None => self.recorded_intrinsics(),
        };
        match join.depth_for(image, recorded, &found) {
            Ok(Ok(depth)) => Ok(DepthStep::Joined(depth)),
            Ok(Err(why)) => Ok(DepthStep::Skip("bad-depth", why)),
            Err(detail) => Err(PoseJoinError::Depth {
                node: join.node.clone(),
                log: image.origin.log.clone(),
                sequence: image.origin.sequence,
                topic: image.origin.topic.clone(),
                stamp_nanos: stamp,
                depth_topic: found.origin.topic.clone(),
                depth_stamp_nanos: found.origin.stamp_nanos,
                detail: Box::new(detail),
            }),
        }
    }

    /// What the poses say about `image` now: found, wait, or why not, with the live rules
    /// (a pose after the image must come within the gap, or it never will).
    fn lookup(&self, image: &Image) -> Lookup {
        let lookup = match self.match_by {
            MatchBy::Time => {
                self.poses
                    .at_time(image.origin.stamp_nanos, self.max_gap_nanos, self.online)
            }
            MatchBy::Index => match self.poses.by_index.get(&image.origin.sequence) {
                Some(p) => Lookup::Found(*p, None),
                None => Lookup::Missing(
                    "no-pose",
                    format!(
                        "frame index {} is not in the trajectory (lost or absent)",
                        image.origin.sequence
                    ),
                ),
            },
        };
        let stamp = image.origin.stamp_nanos;
        let waited = crate::clock::wall_clock_nanos().saturating_sub(stamp);
        match lookup {
            // Live, a pose after the image must come within the gap, or it never will;
            // while none has come at all, the arm's stream has not begun.
            Lookup::Wait
                if self.online && waited > self.max_gap_nanos && self.poses.by_time.is_empty() =>
            {
                Lookup::BeforeFirstPose
            }
            Lookup::Wait if self.online && waited > self.max_gap_nanos => Lookup::Missing(
                "stale-poses",
                format!(
                    "no pose after it {} ms after capture (the newest is at {} ns)",
                    waited / 1_000_000,
                    self.poses.by_time.back().map_or(0, |(t, ..)| *t)
                ),
            ),
            other => other,
        }
    }

    /// Emits every pending image that can be resolved now, in order.
    fn drain(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        while let Some(image) = self.pending.front() {
            let lookup = self.lookup(image);
            let (world_from_camera, arm) = match lookup {
                Lookup::Wait => return Ok(()),
                Lookup::Found(p, arm) => (p, arm),
                Lookup::BeforeFirstPose => {
                    self.pending.pop_front();
                    out.filter("before-first-pose");
                    continue;
                }
                Lookup::AfterLastPose => {
                    self.pending.pop_front();
                    out.filter("after-last-pose");
                    continue;
                }
                // Interrupted, the arm's stream stops being read first: a frame whose pose
                // after it never came is the stopped recording's tail, not a lost frame.
                Lookup::Missing("stale-poses", _) if out.is_interrupted() => {
                    self.pending.pop_front();
                    out.filter("after-last-pose");
                    continue;
                }
                Lookup::Missing(reason, why) => {
                    self.skip_front(out, reason, why);
                    continue;
                }
            };
            let Some(intrinsics) = self.intrinsics_for(image) else {
                if self.calibration_ended {
                    return Err(PoseJoinError::NoIntrinsics {
                        log: image.origin.log.to_string(),
                        topic: image.origin.topic.to_string(),
                    }
                    .into());
                }
                return Ok(());
            };
            let depth = match self.depth_of(image)? {
                DepthStep::Wait => return Ok(()),
                DepthStep::NotJoined => None,
                DepthStep::Joined(d) => Some(Arc::new(d)),
                DepthStep::Skip(reason, why) => {
                    self.skip_front(out, reason, why);
                    continue;
                }
            };
            let image = self.pending.pop_front().expect("front exists");
            if self.match_by == MatchBy::Time {
                self.poses.prune_before(image.origin.stamp_nanos);
            }
            if let Some(join) = &mut self.depth {
                join.prune_before(image.origin.stamp_nanos);
            }
            // Frames taken while the gripper moves (a negative state) stay: the reference
            // leaves them in the trajectory and only synthesizes no views of them
            // (`perturb-sample`) and pairs none of them (`nvs-pairs`).
            // A gripper file or topic named in the graph wins over the arm's own reading.
            let gripper = self.gripper.of(&image.origin).or_else(|| {
                self.poses
                    .gripper_state_near(image.origin.stamp_nanos)
                    .map(f64::from)
            });
            if out.is_connected(POSES_OUT) {
                let pose = Pose {
                    origin: image.origin.clone(),
                    world_from_camera,
                    arm: None,
                };
                out.emit(POSES_OUT, Frame::Pose(Arc::new(pose)))?;
            }
            out.emit(
                POSED,
                Frame::PosedImage(Arc::new(PosedImage {
                    image,
                    world_from_camera,
                    intrinsics,
                    gripper,
                    arm,
                    depth,
                })),
            )?;
        }
        Ok(())
    }

    fn add_pose(&mut self, pose: &Pose) -> Result<(), BoxError> {
        let stamp = pose.origin.stamp_nanos;
        if let Some((latest, ..)) = self.poses.by_time.back()
            && stamp < *latest
        {
            return Err(PoseJoinError::OutOfOrder {
                topic: pose.origin.topic.to_string(),
                stamp_nanos: stamp,
                latest_nanos: *latest,
            }
            .into());
        }
        self.poses
            .by_time
            .push_back((stamp, pose.world_from_camera, pose.arm));
        if self.online {
            let oldest = stamp.saturating_sub(self.history_nanos);
            while self.poses.by_time.len() > 1
                && self
                    .poses
                    .by_time
                    .front()
                    .is_some_and(|(t, ..)| *t < oldest)
            {
                self.poses.by_time.pop_front();
                self.poses.trimmed = true;
            }
        }
        Ok(())
    }
}

impl Operator for PoseJoinOperator {
    fn process(&mut self, port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        match port {
            IMAGES => self.pending.push_back(frame.into_image()?),
            POSES => {
                let pose = frame.into_pose()?;
                self.add_pose(&pose)?;
            }
            CALIBRATION => {
                let c = frame.into_calibration()?;
                if self.calibration.is_none() {
                    self.calibration = Some(c);
                }
            }
            DEPTH | DEPTH_CALIBRATION => {
                // Invariant: build() made the join wherever `depth` is connected, which
                // check() requires of `depth_calibration` too.
                let join = self
                    .depth
                    .as_mut()
                    .ok_or_else(|| UnknownPort::of::<PoseJoin>(port))?;
                if port == DEPTH {
                    join.add(frame.into_depth()?)?;
                } else {
                    let c = frame.into_calibration()?;
                    if join.calibration.is_none() {
                        join.calibration = Some(c);
                    }
                }
            }
            other => return Err(UnknownPort::of::<PoseJoin>(other).into()),
        }
        self.drain(out)
    }

    fn tick_interval(&self) -> Option<std::time::Duration> {
        self.online.then_some(STALE_CHECK)
    }

    fn tick(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        self.drain(out)
    }

    fn input_ended(&mut self, port: usize, out: &mut Emitter) -> Result<(), BoxError> {
        match port {
            POSES => self.poses.ended = true,
            CALIBRATION => self.calibration_ended = true,
            DEPTH => {
                if let Some(join) = &mut self.depth {
                    join.ended = true;
                }
            }
            DEPTH_CALIBRATION => {
                if let Some(join) = &mut self.depth {
                    join.calibration_ended = true;
                }
            }
            _ => {}
        }
        self.drain(out)
    }

    fn flush(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        self.poses.ended = true;
        self.calibration_ended = true;
        if let Some(join) = &mut self.depth {
            join.ended = true;
            join.calibration_ended = true;
        }
        self.drain(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{FrameOrigin, PixelFormat};
    use approx::assert_relative_eq;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    #[test]
    fn port_indices_name_the_declared_ports() {
        crate::operator::assert_port_indices(
            PoseJoin::INPUTS,
            &[
                (IMAGES, "images"),
                (POSES, "poses"),
                (CALIBRATION, "calibration"),
                (DEPTH, "depth"),
                (DEPTH_CALIBRATION, "depth_calibration"),
            ],
        );
        crate::operator::assert_port_indices(
            PoseJoin::OUTPUTS,
            &[(POSED, "posed"), (POSES_OUT, "poses")],
        );
    }

    fn origin(sequence: u64, stamp_nanos: u64) -> FrameOrigin {
        FrameOrigin {
            log: "log.mcap".into(),
            topic: "/cam".into(),
            sequence,
            stamp_nanos,
        }
    }

    fn image(sequence: u64, stamp_ms: u64) -> Frame {
        Frame::Image(Arc::new(Image {
            origin: origin(sequence, stamp_ms * 1_000_000),
            frame_id: "cam".into(),
            width: 4,
            height: 2,
            format: PixelFormat::Rgb8,
            pixels: bytes::Bytes::from(vec![0; 24]),
            from_recorded: crate::frame::PixelMap::IDENTITY,
            rectified_to: None,
            encoded: None,
        }))
    }

    fn pose(stamp_ms: u64, x: f64, yaw: f64) -> Frame {
        Frame::Pose(Arc::new(Pose {
            origin: origin(0, stamp_ms * 1_000_000),
            world_from_camera: Isometry3::from_parts(
                Translation3::new(x, 0.0, 0.0),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
            ),
            arm: None,
        }))
    }

    fn operator(max_gap_secs: f64) -> PoseJoinOperator {
        PoseJoinOperator {
            gripper: GripperStates::None,
            max_gap_nanos: (max_gap_secs * 1e9) as u64,
            match_by: MatchBy::Time,
            intrinsics: Some(
                IntrinsicsParams {
                    fx: 100.0,
                    fy: 100.0,
                    cx: 1.5,
                    cy: 0.5,
                }
                .to_intrinsics(),
            ),
            calibration: None,
            calibration_ended: true,
            poses: PoseTable::default(),
            pending: VecDeque::new(),
            online: false,
            history_nanos: 2_000_000_000,
            depth: None,
        }
    }

    #[test]
    fn interpolates_between_bracketing_poses_whatever_the_arrival_order() {
        // Images first, then poses; and poses first, then images: the same output.
        for images_first in [true, false] {
            let mut op = operator(0.5);
            let (mut out, rx, counters) = Emitter::capture(1);
            let images = [image(0, 25), image(1, 100), image(2, 300)];
            let poses = [pose(0, 0.0, 0.0), pose(100, 1.0, 0.4), pose(200, 2.0, 0.4)];
            let (first, second, first_port, second_port) = if images_first {
                (&images[..], &poses[..], IMAGES, POSES)
            } else {
                (&poses[..], &images[..], POSES, IMAGES)
            };
            for f in first {
                op.process(first_port, f.clone(), &mut out).unwrap();
            }
            for f in second {
                op.process(second_port, f.clone(), &mut out).unwrap();
            }
            op.input_ended(POSES, &mut out).unwrap();
            op.flush(&mut out).unwrap();
            let posed: Vec<_> = rx[0].try_iter().collect();
            assert_eq!(posed.len(), 2, "the image after the last pose is dropped");
            let Frame::PosedImage(p0) = &posed[0] else {
                panic!()
            };
            assert_relative_eq!(
                p0.world_from_camera.translation.vector,
                Vector3::new(0.25, 0.0, 0.0),
                epsilon = 1e-12
            );
            assert_relative_eq!(p0.world_from_camera.rotation.angle(), 0.1, epsilon = 1e-12);
            assert_eq!(p0.intrinsics.width, 4);
            let Frame::PosedImage(p1) = &posed[1] else {
                panic!()
            };
            assert_relative_eq!(
                p1.world_from_camera.translation.vector,
                Vector3::new(1.0, 0.0, 0.0),
                epsilon = 1e-12
            );
            let skipped = counters.skipped.lock().unwrap();
            assert_eq!(skipped["no-pose"].count, 1);
            assert!(
                skipped["no-pose"].first.contains("frame 2"),
                "{}",
                skipped["no-pose"].first
            );
        }
    }

    #[test]
    fn a_gap_wider_than_allowed_drops_the_frame_and_counts_it() {
        let mut op = operator(0.05);
        let (mut out, rx, counters) = Emitter::capture(1);
        op.process(POSES, pose(0, 0.0, 0.0), &mut out).unwrap();
        op.process(POSES, pose(100, 1.0, 0.0), &mut out).unwrap();
        op.process(IMAGES, image(0, 50), &mut out).unwrap();
        op.process(IMAGES, image(1, 100), &mut out).unwrap();
        op.flush(&mut out).unwrap();
        assert_eq!(
            rx[0].try_iter().count(),
            1,
            "the exact match at 100 ms is kept"
        );
        assert_eq!(counters.skipped.lock().unwrap()["pose-gap"].count, 1);
    }

    #[test]
    fn poses_out_of_time_order_are_an_error() {
        let mut op = operator(0.5);
        let (mut out, _rx, _) = Emitter::capture(1);
        op.process(POSES, pose(100, 0.0, 0.0), &mut out).unwrap();
        let err = op.process(POSES, pose(50, 0.0, 0.0), &mut out).unwrap_err();
        assert!(err.to_string().contains("must come in time order"), "{err}");
    }

    #[test]
    fn the_intrinsics_parameter_is_an_opencv_calibration_with_pixel_centres_at_integers() {
        // A 4 x 2 image's centre is (1.5, 0.5) in OpenCV's pixel coordinates and (2, 1) in
        // ours: a parameter taken as it is would put the principal point half a pixel off.
        let config: PoseJoinConfig =
            toml::from_str("intrinsics = { fx = 100.0, fy = 90.0, cx = 1.5, cy = 0.5 }").unwrap();
        let ctx = NodeContext {
            node: "j".into(),
            graph_dir: ".".into(),
            seed: 0,
            mode: crate::operator::Mode::Offline,
            connected_inputs: vec!["images", "poses"],
            graph: Default::default(),
            wiring: Default::default(),
        };
        let Ok(Built::Operator(mut op)) = PoseJoin::build(config, &ctx) else {
            panic!("pose-join builds an operator");
        };
        let (mut out, rx, _) = Emitter::capture(2);
        op.process(POSES, pose(0, 0.0, 0.0), &mut out).unwrap();
        op.process(POSES, pose(100, 0.0, 0.0), &mut out).unwrap();
        op.process(IMAGES, image(0, 50), &mut out).unwrap();
        op.input_ended(POSES, &mut out).unwrap();
        op.flush(&mut out).unwrap();
        let posed: Vec<_> = rx[0].try_iter().collect();
        let [Frame::PosedImage(p)] = &posed[..] else {
            panic!("one posed image, found {posed:?}");
        };
        let k = p.intrinsics;
        assert_eq!(
            (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
            (100.0, 90.0, 2.0, 1.0, 4, 2)
        );
    }

    #[test]
    fn check_needs_one_pose_source_and_one_intrinsics_source() {
        let config: PoseJoinConfig = toml::from_str("").unwrap();
        let ctx = NodeContext {
            node: "j".into(),
            graph_dir: ".".into(),
            seed: 0,
            mode: crate::operator::Mode::Offline,
            connected_inputs: vec!["images"],
            graph: Default::default(),
            wiring: Default::default(),
        };
        let problems = PoseJoin::check(&config, &ctx);
        let messages: Vec<&str> = problems.iter().map(|p| p.message.as_str()).collect();
        assert_eq!(
            messages,
            [
                "no poses: connect the `poses` input or give a `trajectory` file",
                "no intrinsics: connect the `calibration` input or give `intrinsics`",
            ]
        );
    }
    #[test]
    fn online_images_older_than_the_history_or_with_stale_poses_are_refused_and_counted() {
        let mut op = operator(0.1);
        op.online = true;
        op.history_nanos = 1_000_000_000;
        let (mut out, rx, counters) = Emitter::capture(2);
        // Poses from 0 to 5 s every 100 ms: only the last second of them is kept.
        for i in 0..=50 {
            op.process(POSES, pose(i * 100, i as f64, 0.0), &mut out)
                .unwrap();
        }
        assert_eq!(
            op.poses.by_time.front().map(|(t, ..)| *t),
            Some(4_000_000_000)
        );
        op.process(IMAGES, image(0, 2_000), &mut out).unwrap();
        // Inside the history, bracketed: joined, and its pose goes out alone too.
        op.process(IMAGES, image(1, 4_550), &mut out).unwrap();
        // After the newest pose, captured long ago on the wall clock: the poses are stale.
        op.process(IMAGES, image(2, 5_050), &mut out).unwrap();
        let posed: Vec<Frame> = rx[POSED].try_iter().collect();
        let alone: Vec<Frame> = rx[POSES_OUT].try_iter().collect();
        assert_eq!(posed.len(), 1);
        assert_eq!(posed[0].origin().sequence, 1);
        assert_eq!(alone.len(), 1);
        assert_eq!(alone[0].origin(), posed[0].origin());
        let skipped = counters.skipped.lock().unwrap();
        assert_eq!(skipped["older-than-history"].count, 1);
        assert_eq!(skipped["stale-poses"].count, 1);
        drop(skipped);
        // An image from the future (a clock ahead) is waited for, not refused.
        let future = crate::clock::wall_clock_nanos() / 1_000_000 + 60_000;
        op.process(IMAGES, image(3, future), &mut out).unwrap();
        op.tick(&mut out).unwrap();
        assert_eq!(op.pending.len(), 1);
    }

    fn arm_pose(stamp_ms: u64, x: f64, width_m: f64, state: i8) -> Frame {
        let Frame::Pose(p) = pose(stamp_ms, x, 0.0) else {
            panic!("pose() makes poses")
        };
        Frame::Pose(Arc::new(Pose {
            arm: Some(ArmReading {
                ee_from_camera: Isometry3::translation(0.0, 0.0, 0.1),
                gripper: Some(crate::frame::GripperReading { width_m, state }),
            }),
            ..(*p).clone()
        }))
    }

    #[test]
    fn online_the_arm_reading_goes_with_the_image_and_images_before_the_first_pose_are_filtered() {
        let mut op = operator(0.5);
        op.online = true;
        let (mut out, rx, counters) = Emitter::capture(2);
        // Captured before the arm's first pose: the stream had not begun.
        op.process(IMAGES, image(0, 50), &mut out).unwrap();
        op.process(POSES, arm_pose(100, 0.0, 0.08, 0), &mut out)
            .unwrap();
        op.process(POSES, arm_pose(200, 1.0, 0.06, -1), &mut out)
            .unwrap();
        // A quarter of the way: the width interpolated, the state of the nearer pose.
        op.process(IMAGES, image(1, 125), &mut out).unwrap();
        op.process(IMAGES, image(2, 190), &mut out).unwrap();
        let posed: Vec<Frame> = rx[POSED].try_iter().collect();
        let [Frame::PosedImage(a), Frame::PosedImage(b)] = posed.as_slice() else {
            panic!("expected two posed images, got {}", posed.len());
        };
        let arm = a.arm.unwrap();
        assert!((arm.gripper_width_m.unwrap() - 0.075).abs() < 1e-12);
        assert_eq!(arm.ee_from_camera, Isometry3::translation(0.0, 0.0, 0.1));
        assert_eq!((a.gripper, b.gripper), (Some(0.0), Some(-1.0)));
        assert_eq!(counters.filtered.lock().unwrap()["before-first-pose"], 1);
        assert!(counters.skipped.lock().unwrap().is_empty());
    }

    /// A recording stopped by Ctrl-C ends its pose stream with the last camera frame still
    /// waiting for a later pose: the tail, like the head, is filtered; a frame long after the
    /// last pose is loss; offline every frame after the last pose is loss.
    #[test]
    fn online_images_just_after_the_last_pose_when_the_stream_ends_are_the_tail_not_loss() {
        let mut op = operator(0.1);
        op.online = true;
        let (mut out, rx, counters) = Emitter::capture(2);
        // Live stamps (wall clock), so the images wait for a later pose rather than being
        // refused as `stale-poses` at once.
        let now = crate::clock::wall_clock_nanos() / 1_000_000;
        op.process(POSES, arm_pose(now, 0.0, 0.08, 0), &mut out)
            .unwrap();
        op.process(POSES, arm_pose(now + 10, 0.1, 0.08, 0), &mut out)
            .unwrap();
        op.process(IMAGES, image(0, now + 5), &mut out).unwrap();
        // 80 ms after the last pose, and 400 ms after it.
        op.process(IMAGES, image(1, now + 90), &mut out).unwrap();
        op.process(IMAGES, image(2, now + 410), &mut out).unwrap();
        op.input_ended(POSES, &mut out).unwrap();
        assert_eq!(rx[POSED].try_iter().count(), 1);
        assert_eq!(counters.filtered.lock().unwrap()["after-last-pose"], 1);
        assert_eq!(counters.skipped.lock().unwrap()["no-pose"].count, 1);

        let mut op = operator(0.1);
        let (mut out, _rx, counters) = Emitter::capture(2);
        op.process(POSES, arm_pose(100, 0.0, 0.08, 0), &mut out)
            .unwrap();
        op.process(IMAGES, image(0, 150), &mut out).unwrap();
        op.input_ended(POSES, &mut out).unwrap();
        assert_eq!(
            counters.skipped.lock().unwrap()["no-pose"].count,
            1,
            "offline"
        );
        assert!(counters.filtered.lock().unwrap().is_empty());
    }

    fn depth(stamp_ms: u64, metres: f32) -> Frame {
        Frame::Depth(Arc::new(DepthImage {
            origin: FrameOrigin {
                log: "log.mcap".into(),
                topic: "/depth".into(),
                sequence: 0,
                stamp_nanos: stamp_ms * 1_000_000,
            },
            frame_id: "depth".into(),
            width: 4,
            height: 2,
            metres: vec![metres; 8].into(),
            from_recorded: PixelMap::IDENTITY,
        }))
    }

    /// The test operator joining depth within 5 ms.
    fn depth_operator() -> PoseJoinOperator {
        let mut op = operator(0.5);
        op.depth = Some(DepthJoin {
            node: "join".into(),
            frames: VecDeque::new(),
            ended: false,
            max_offset_nanos: 5_000_000,
            max_median_m: 20.0,
            calibrated: false,
            calibration: None,
            calibration_ended: true,
            colour_from_depth: Isometry3::identity(),
        });
        op
    }

    fn joined_depth(rx: &crossbeam_channel::Receiver<Frame>) -> Vec<Option<f32>> {
        rx.try_iter()
            .map(|f| match f {
                Frame::PosedImage(p) => p.depth.as_ref().map(|d| d.metres[0]),
                other => panic!("{other:?}"),
            })
            .collect()
    }

    #[test]
    fn depth_joins_the_nearest_frame_within_the_offset_once_no_nearer_can_come() {
        let mut op = depth_operator();
        let (mut out, rx, counters) = Emitter::capture(2);
        op.process(POSES, pose(0, 0.0, 0.0), &mut out).unwrap();
        op.process(POSES, pose(200, 0.0, 0.0), &mut out).unwrap();
        op.process(IMAGES, image(0, 100), &mut out).unwrap();
        op.process(IMAGES, image(1, 150), &mut out).unwrap();
        op.process(DEPTH, depth(97, 1.0), &mut out).unwrap();
        op.process(DEPTH, depth(104, 2.0), &mut out).unwrap();
        assert!(
            rx[0].try_iter().next().is_none(),
            "a nearer depth frame may still come"
        );
        // 106 ms is past 100 + 5, so no nearer frame can come: 97 ms (3 ms off) wins over
        // 104 ms (4 ms off).
        op.process(DEPTH, depth(106, 3.0), &mut out).unwrap();
        assert_eq!(joined_depth(&rx[0]), vec![Some(1.0)]);
        // Frame 1 at 150 ms has none within 5 ms: a counted skip once the stream ends.
        op.input_ended(DEPTH, &mut out).unwrap();
        op.flush(&mut out).unwrap();
        assert!(rx[0].try_iter().next().is_none());
        let skipped = counters.skipped.lock().unwrap();
        assert_eq!(skipped["no-depth"].count, 1);
        assert!(
            skipped["no-depth"].first.contains("frame 1")
                && skipped["no-depth"]
                    .first
                    .contains("nearest before: 106000000 ns"),
            "{}",
            skipped["no-depth"].first
        );
    }

    #[test]
    fn blank_depth_is_a_counted_skip_and_an_absurd_median_an_error() {
        let mut op = depth_operator();
        let (mut out, rx, counters) = Emitter::capture(2);
        op.process(POSES, pose(0, 0.0, 0.0), &mut out).unwrap();
        op.process(POSES, pose(300, 0.0, 0.0), &mut out).unwrap();
        op.process(DEPTH, depth(100, 0.0), &mut out).unwrap();
        op.process(DEPTH, depth(200, 30.0), &mut out).unwrap();
        op.process(IMAGES, image(0, 100), &mut out).unwrap();
        assert!(rx[0].try_iter().next().is_none());
        assert!(
            counters.skipped.lock().unwrap()["bad-depth"]
                .first
                .contains("holds no reading")
        );
        op.input_ended(DEPTH, &mut out).unwrap();
        let e = op
            .process(IMAGES, image(1, 200), &mut out)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("node `join`")
                && e.contains("log.mcap frame 1")
                && e.contains("median reading is 30 m")
                && e.contains("depth_scale"),
            "{e}"
        );
        let e = op.process(DEPTH, depth(150, 1.0), &mut out).unwrap_err();
        assert!(
            e.to_string().contains("depth must come in time order"),
            "{e}"
        );
    }

    #[test]
    fn depth_of_another_size_without_its_calibration_is_an_error_naming_both_sizes() {
        let mut op = depth_operator();
        let (mut out, _rx, _) = Emitter::capture(2);
        op.process(POSES, pose(0, 0.0, 0.0), &mut out).unwrap();
        op.process(POSES, pose(300, 0.0, 0.0), &mut out).unwrap();
        let mut small = (*depth(100, 1.0).into_depth().unwrap()).clone();
        small.width = 2;
        small.metres = vec![1.0; 4].into();
        op.process(DEPTH, Frame::Depth(Arc::new(small)), &mut out)
            .unwrap();
        op.input_ended(DEPTH, &mut out).unwrap();
        let e = op
            .process(IMAGES, image(0, 100), &mut out)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("the depth image is 2x2 and the colour camera 4x2"),
            "{e}"
        );
    }
}
