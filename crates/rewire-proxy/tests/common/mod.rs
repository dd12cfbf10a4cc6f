//! Helpers shared by the proxy's test files: raw Env streams (any request, any size), the
//! "still serving" check, and requests.
#![allow(dead_code)]

use rewire_proto::v1::{self as pb, env_client::EnvClient, env_request::Request};

/// Sends `requests` on one raw stream and returns the responses and the final status.
pub async fn raw_session(endpoint: &str, requests: Vec<Request>) -> (usize, Option<tonic::Status>) {
    raw_session_limited(endpoint, requests, rewire_client::MAX_MESSAGE_BYTES).await
}

/// [`raw_session`] with the client's own message limit at `limit` bytes (above the servers'
/// to send them oversized messages).
pub async fn raw_session_limited(
    endpoint: &str,
    requests: Vec<Request>,
    limit: usize,
) -> (usize, Option<tonic::Status>) {
    let mut client = EnvClient::connect(endpoint.to_string())
        .await
        .unwrap()
        .max_encoding_message_size(limit)
        .max_decoding_message_size(limit);
    let outbound = futures::stream::iter(
        requests
            .into_iter()
            .map(|r| pb::EnvRequest { request: Some(r) }),
    );
    let mut inbound = match client.session(outbound).await {
        Ok(response) => response.into_inner(),
        Err(status) => return (0, Some(status)),
    };
    let mut answered = 0;
    loop {
        match inbound.message().await {
            Ok(Some(_)) => answered += 1,
            Ok(None) => return (answered, None),
            Err(status) => return (answered, Some(status)),
        }
    }
}

/// A good session still gets all its answers from `endpoint`.
pub async fn assert_serves(endpoint: &str) {
    let (answered, status) = raw_session(
        endpoint,
        vec![make("CartPole-v1", 1), reset(), discrete(vec![1])],
    )
    .await;
    assert!(
        status.is_none(),
        "a good session failed at {endpoint}: {status:?}"
    );
    assert_eq!(answered, 3, "a good session after bad input at {endpoint}");
}

pub fn make(env_id: &str, num_envs: u32) -> Request {
    make_with(env_id, num_envs, Default::default())
}

pub fn make_with(
    env_id: &str,
    num_envs: u32,
    kwargs: std::collections::HashMap<String, pb::KwargValue>,
) -> Request {
    Request::Make(pb::Make {
        env_id: env_id.into(),
        num_envs,
        kwargs,
    })
}

pub fn reset() -> Request {
    Request::Reset(pb::Reset { seed: Some(0) })
}

pub fn discrete(values: Vec<i64>) -> Request {
    Request::Step(pb::Step {
        actions: Some(pb::step::Actions::Discrete(pb::DiscreteActions { values })),
    })
}

pub fn continuous(shape: Vec<u32>, data: Vec<f32>) -> Request {
    Request::Step(pb::Step {
        actions: Some(pb::step::Actions::Continuous(pb::Tensor { shape, data })),
    })
}
