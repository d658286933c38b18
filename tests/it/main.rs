//! The integration tests, one binary (as ripgrep lays them out): one link of the engine and
//! its dependencies instead of one per file, which kept the first build and CI slow and
//! their disk large on a 2-core machine. Each module is one area, named as its file.

mod support;

// The camera tests play real GStreamer pipelines: built with `--features gstreamer` (CI runs
// them so); without the feature, graph_check tests that a camera graph fails with what to do.

mod augment_graph;
mod bulk_run;
mod cli;
mod docs_examples;
mod experiment;
#[cfg(feature = "gstreamer")]
mod franka_live;
#[cfg(feature = "gstreamer")]
mod franka_poses;
#[cfg(feature = "gstreamer")]
mod franka_record;
mod franka_sim;
mod fuzz;
mod graph_check;
#[cfg(feature = "gstreamer")]
mod gst_camera;
mod import_reference;
mod layering;
mod lerobot_dataset;
mod lerobot_loader;
mod live_loop;
mod mcap_depth;
mod mcap_encodings;
mod mcap_pipeline;
mod mcap_python_reader;
mod mcap_real_files;
mod models_diffusion;
mod models_policy;
mod models_reference;
mod models_samplers;
mod pixel_centres;
mod pose_files;
mod procs;
mod reallogs;
mod recorder_roundtrip;
mod reference_finetune;
mod runtime_run;
mod shard_python_reader;
mod shm_live;
mod sim_depth_warp;
mod sim_loop;
mod torch_policy;
mod train_policy;
