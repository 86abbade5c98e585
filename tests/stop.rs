//! A stop request (`indoor_geonet::stop`, what the Python package sends on Ctrl-C)
//! ends training after the step in progress with a checkpoint that resumes exactly, and
//! `prepare` after its current snippets, resumably. One test in its own binary: the
//! request is process-wide and would stop any other run in the same process.

mod common;

use indoor_geonet::Error;
use indoor_geonet::stop::{clear_stop_request, request_stop};
use indoor_geonet::train::run_state::complete_checkpoints;
use indoor_geonet::train::{TrainInvocation, train};

#[test]
fn a_stop_request_ends_work_at_a_safe_point_and_the_work_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let data = common::tiny_dataset(dir.path(), 24);
    let mut straight = common::fast_config(&data, &dir.path().join("straight"), 3);
    straight.validate_every = 100;
    let a = train(&straight, &TrainInvocation::default()).unwrap();

    // Asked to stop before it starts: one step, its checkpoint, then the error.
    let mut stopped = straight.clone();
    stopped.out_dir = dir.path().join("stopped");
    request_stop();
    let e = train(&stopped, &TrainInvocation::default()).unwrap_err();
    clear_stop_request();
    let Error::Interrupted { message } = &e else { panic!("expected Interrupted, found {e}") };
    assert!(message.contains("after step 1 of 3") && message.contains("--resume"), "{message}");
    assert_eq!(complete_checkpoints(&stopped.out_dir.join("checkpoints")), vec![1]);
    assert!(!stopped.out_dir.join("model.safetensors").exists(), "an interrupted run writes no final model");
    let b = train(&stopped, &TrainInvocation { resume: true, progress: false }).unwrap();
    assert_eq!(b.steps, 3);
    // The learned weights are the uninterrupted run's, bit for bit. (The batch-norm
    // running statistics are not compared: burn's running state is synchronised lazily,
    // when a checkpoint is written, so a run checkpointed at step 1 averages them at
    // another moment than one that was not; tests/resume.rs checkpoints both runs alike.)
    let (straight_weights, resumed_weights) = (common::learned_tensors(&a.model_path), common::learned_tensors(&b.model_path));
    let differ: Vec<&str> = straight_weights.iter().zip(&resumed_weights).filter(|(x, y)| x != y).map(|(x, _)| x.0.as_str()).collect();
    assert!(differ.is_empty(), "stopped and resumed, these tensors differ from the uninterrupted run's: {differ:?}");

    // prepare: stopped before its first snippet, then a second run finishes it.
    let seq = dir.path().join("seq0");
    let reader = || -> Vec<Box<dyn indoor_geonet::data::SequenceReader>> {
        vec![Box::new(indoor_geonet::data::TumReader::open(&seq, None).unwrap())]
    };
    let mut config = indoor_geonet::data::PrepareConfig::new(dir.path().join("prepared_again"));
    (config.snippet_len, config.stride, config.height, config.width) = (3, 2, common::H, common::W);
    request_stop();
    let e = indoor_geonet::data::prepare(&reader(), &config).unwrap_err();
    clear_stop_request();
    assert!(matches!(&e, Error::Interrupted { message } if message.contains("run it again")), "{e}");
    let s = indoor_geonet::data::prepare(&reader(), &config).unwrap();
    assert!(s.written > 0 && s.train > 0, "{s}");
}
