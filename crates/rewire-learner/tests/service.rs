//! The Learner gRPC service on 127.0.0.1:0, training on the in-process toy envs.

use rewire_proto::v1::{self as pb, learner_client::LearnerClient};
use tokio::net::TcpListener;

async fn start() -> (
    LearnerClient<tonic::transport::Channel>,
    tokio::sync::oneshot::Sender<()>,
) {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(rewire_learner::service::run_server(listener, async {
        let _ = stopped.await;
    }));
    let client = LearnerClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    (client, stop)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn train_streams_progress_then_evaluate_and_status() {
    let (mut client, _stop) = start().await;
    let out = std::env::temp_dir().join(format!("rewire-learner-svc-{}", std::process::id()));
    let request = pb::TrainRequest {
        endpoint: "toy://".into(),
        env_id: "Point-v0".into(),
        algo: "ppo".into(),
        steps: 1024,
        seed: 5,
        out_dir: out.display().to_string(),
        config_toml: "num_envs = 4\nnum_steps = 32\nnum_minibatches = 2\nupdate_epochs = 2\neval_episodes = 4\n".into(),
    };
    let mut stream = client.train(request).await.unwrap().into_inner();
    let (mut updates, mut done) = (0, None);
    while let Some(msg) = stream.message().await.unwrap() {
        match msg.event.unwrap() {
            pb::train_progress::Event::Update(u) => {
                updates += 1;
                assert!(u.metrics.iter().any(|m| m.name == "charts/SPS"));
            }
            pb::train_progress::Event::Done(d) => done = Some(d),
        }
    }
    let done = done.expect("a Done event");
    assert_eq!(updates, 8, "1024 steps / 128 per rollout");
    assert_eq!(done.env_steps, 1024);
    assert!(done.summary_json.contains("eval_return_mean"));

    let eval = client
        .evaluate(pb::EvaluateRequest {
            endpoint: "toy://".into(),
            checkpoint_dir: done.checkpoint_dir.clone(),
            episodes: 3,
            seed: 7,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(eval.returns.len(), 3);
    assert_eq!(eval.lengths, vec![50, 50, 50]);

    let status = client
        .status(pb::StatusRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.jobs.len(), 1);
    assert_eq!(status.jobs[0].state, pb::job::State::Done as i32);
    assert_eq!(status.jobs[0].env_steps, 1024);
    std::fs::remove_dir_all(&out).ok();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_get_clear_statuses() {
    let (mut client, _stop) = start().await;
    let bad_key = client
        .train(pb::TrainRequest {
            endpoint: "toy://".into(),
            env_id: "Point-v0".into(),
            algo: "ppo".into(),
            steps: 100,
            out_dir: "/tmp/unused".into(),
            config_toml: "clip_coeff = 0.1\n".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(bad_key.code(), tonic::Code::InvalidArgument);
    assert!(
        bad_key.message().contains("clip_coeff"),
        "{}",
        bad_key.message()
    );

    let missing = client
        .evaluate(pb::EvaluateRequest {
            endpoint: "toy://".into(),
            checkpoint_dir: "/nonexistent/checkpoint".into(),
            episodes: 1,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(missing.code(), tonic::Code::NotFound);

    // An unreachable Env endpoint fails the stream with UNAVAILABLE.
    let mut stream = client
        .train(pb::TrainRequest {
            endpoint: "http://127.0.0.1:1".into(),
            env_id: "Hopper-v5".into(),
            algo: "ppo".into(),
            steps: 100,
            out_dir: std::env::temp_dir()
                .join("rewire-learner-unavail")
                .display()
                .to_string(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let err = loop {
        match stream.message().await {
            Ok(Some(_)) => continue,
            Ok(None) => panic!("stream ended without an error"),
            Err(status) => break status,
        }
    };
    assert_eq!(err.code(), tonic::Code::Unavailable, "{err:?}");
}
