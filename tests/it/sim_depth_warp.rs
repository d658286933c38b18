//! The push-3d scene and depth in the sim's logs: a push-3d log with depth reads back as
//! rendered (scene metadata, `/camera/depth` in millimetres), the expert still pushes the
//! box home on most seeds, and the depth reprojection meets its goals against the exact
//! render on fixed seeds (schemas/sim.md, "The push-3d scene"; docs/benchmarks.md).

use dmdflow::augment::depth_warp::Method;
use dmdflow::codecs::Message;
use dmdflow::mcapio::{LogReader, ReadOptions};
use dmdflow::sim::record::{self, DEPTH_TOPIC, IMAGE_TOPIC, RecordOptions, RecordedScene};
use dmdflow::sim::synth_check::{CheckOptions, DepthSource, Synth, check, demo_options};
use dmdflow::sim::{ExpertOptions, Scene, SceneKind, push_demo, render, render_with_depth};

#[test]
fn sim_push_3d_log_with_depth_reads_back_as_rendered() {
    let dir = tempfile::tempdir().unwrap();
    let options = RecordOptions {
        out: dir.path().join("push3d.mcap"),
        seed: 3,
        width: 160,
        height: 120,
        jpeg_quality: 90,
        play_steps: None,
        expert: ExpertOptions::default(),
        scene: SceneKind::Push3d,
        depth: true,
    };
    let summary = record::record(&options).unwrap();
    let (scene, demo) = record::episode(&options).unwrap();
    assert_eq!(scene, Scene::new_push_3d(3));
    let recorded = RecordedScene::read(&options.out).unwrap().unwrap();
    assert_eq!(
        recorded.scene, scene,
        "the metadata holds the whole push-3d scene"
    );
    let k = record::intrinsics(160, 120);
    let mut depths = Vec::new();
    let mut image_stamps = Vec::new();
    for read in LogReader::open(
        &options.out,
        &ReadOptions {
            topics: vec![DEPTH_TOPIC.into(), IMAGE_TOPIC.into()],
            ..Default::default()
        },
    )
    .unwrap()
    {
        match read.unwrap().message.unwrap() {
            Message::RawImage(m) => depths.push(m),
            Message::CompressedImage(c) => image_stamps.push(c.stamp_nanos),
            other => panic!("{:?}", other.kind()),
        }
    }
    assert_eq!(depths.len(), summary.frames);
    for ((frame, msg), stamp) in demo.frames.iter().zip(&depths).zip(&image_stamps) {
        assert_eq!(
            msg.stamp_nanos, *stamp,
            "depth is stamped as its colour image"
        );
        assert_eq!(
            (msg.width, msg.height, msg.step, msg.encoding.as_str()),
            (160, 120, 320, "16UC1")
        );
        assert_eq!(msg.frame_id, "camera");
        let world = recorded.at(frame.stamp_nanos).unwrap();
        let (_, z) = render_with_depth(&world, &frame.world_from_camera, &k);
        for (p, &zm) in z.iter().enumerate() {
            let mm = u16::from_le_bytes([msg.data[2 * p], msg.data[2 * p + 1]]);
            let expected = if zm > 0.0 {
                (f64::from(zm) * 1000.0).round() as u16
            } else {
                0
            };
            assert_eq!(mm, expected, "pixel {p} of frame {}", frame.stamp_nanos);
        }
    }
    // The render synthesizer's world is the recorded one, static objects included.
    let last = demo.frames.last().unwrap();
    let mut world = scene.clone();
    world.puck.center_xy = last.puck_xy;
    assert_eq!(
        render(
            &recorded.at(last.stamp_nanos).unwrap(),
            &last.world_from_camera,
            &k
        ),
        render(&world, &last.world_from_camera, &k)
    );
    // A flat log carries no depth unless asked, and no push-3d fields.
    let flat = RecordOptions {
        out: dir.path().join("flat.mcap"),
        scene: SceneKind::PushFlat,
        depth: false,
        ..options.clone()
    };
    record::record(&flat).unwrap();
    // Asking for the depth topic of a log that has none is refused, naming it.
    match LogReader::open(
        &flat.out,
        &ReadOptions {
            topics: vec![DEPTH_TOPIC.into()],
            ..Default::default()
        },
    ) {
        Ok(reads) => assert_eq!(reads.count(), 0),
        Err(e) => assert!(e.to_string().contains(DEPTH_TOPIC), "{e}"),
    }
    let meta = dmdflow::mcapio::read_metadata(&flat.out, record::SCENE_METADATA)
        .unwrap()
        .unwrap();
    assert!(!meta["scene"].contains("obstacles") && !meta["options"].contains("scene"));
}

#[test]
fn sim_the_expert_pushes_the_box_home_on_most_push_3d_seeds() {
    // "Most", fixed before looking: at least 17 of 20 for the script, 15 of 20 for the
    // experiment's teleoperated demos (the demo gate retries those).
    let script = (0..20)
        .filter(|&s| {
            push_demo(&Scene::new_push_3d(s), &ExpertOptions::default(), s)
                .unwrap()
                .success
        })
        .count();
    let teleop = (0..20)
        .filter(|&s| {
            push_demo(&Scene::new_push_3d(s), &demo_options(), s)
                .unwrap()
                .success
        })
        .count();
    assert!(script >= 17, "script {script}/20");
    assert!(teleop >= 15, "teleoperated {teleop}/20");
}

#[test]
fn sim_depth_reprojection_beats_the_plane_warp_where_the_scene_is_not_a_plane() {
    // Seeds 0..6 fixed up front; the goals of issue #36: on push-3d a median PSNR of 30 dB
    // or more and 6 dB above the warp; on push-flat no worse than the warp.
    let run = |scene| {
        check(&CheckOptions {
            scene,
            seeds: (0..6).collect(),
            width: 320,
            height: 240,
            depth: DepthSource::Exact,
            synths: vec![Synth::Warp, Synth::Depth(Method::Mesh)],
        })
        .unwrap()
    };
    let three = run(SceneKind::Push3d);
    let (warp3, depth3) = (three[0].median_psnr_db(), three[1].median_psnr_db());
    assert!(depth3 >= 30.0, "push-3d depth {depth3:.2} dB");
    assert!(
        depth3 >= warp3 + 6.0,
        "push-3d depth {depth3:.2} dB, warp {warp3:.2} dB"
    );
    let flat = run(SceneKind::PushFlat);
    let (warpf, depthf) = (flat[0].median_psnr_db(), flat[1].median_psnr_db());
    assert!(
        depthf >= warpf,
        "push-flat depth {depthf:.2} dB, warp {warpf:.2} dB"
    );
    // The pushed object lands where the exact render has it.
    assert!(three[1].median_object_error_px() < three[0].median_object_error_px());
}
