//! The shipped security configuration (config/zenoh/hub-secure.json5 and the *-client.json5
//! files) on real Zenoh sessions: a hub router with user/password auth and access control,
//! sessions logging in as cloud, console and edge.
//! - a session without credentials, or with a wrong password, cannot connect at all;
//! - only the console's commands reach an edge (the cloud's are dropped at the hub);
//! - only the cloud may answer plan queries (an edge's queryable is refused at the hub), or
//!   announce itself as a cloud instance (an edge's `_cloud` liveliness token is not seen);
//! - over TLS (certificates made here by the recipe's steps, with rcgen): the roles work, a
//!   client that does not trust the hub's CA, or speaks plain TCP to it, gets no session.

mod port;

use port::free_port;
use std::time::{Duration, Instant};
use zenoh::Session;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn config(file: &str, port: u16) -> zenoh::Config {
    let mut c = zenoh::Config::from_file(format!("{ROOT}/config/zenoh/{file}")).unwrap();
    let endpoint = format!(r#"["tcp/127.0.0.1:{port}"]"#);
    if file == "hub-secure.json5" {
        c.insert_json5("listen/endpoints", &endpoint).unwrap();
        let users = format!(r#""{ROOT}/config/zenoh/users.txt""#);
        c.insert_json5("transport/auth/usrpwd/dictionary_file", &users).unwrap();
    } else {
        c.insert_json5("connect/endpoints", &endpoint).unwrap();
    }
    c
}

async fn login(who: &str, port: u16) -> Session {
    zenoh::open(config(&format!("{who}-client.json5"), port)).await.unwrap()
}

const COMMAND: &str = "dreamfly/f/u1/command";
const PLAN: &str = "dreamfly/f/u1/plan";
/// The same UAV's plan key at one cloud instance.
const INSTANCE_PLAN: &str = "dreamfly/f/u1/plan/a1";

/// Collects what arrives on `sub` until `until` is among it or `within` passes.
async fn gather(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    until: &str,
    within: Duration,
) -> Vec<String> {
    let deadline = Instant::now() + within;
    let mut got = Vec::new();
    while Instant::now() < deadline && !got.iter().any(|g| g == until) {
        if let Ok(Ok(s)) = tokio::time::timeout(Duration::from_millis(50), sub.recv_async()).await {
            got.push(String::from_utf8_lossy(&s.payload().to_bytes()).into_owned());
        }
    }
    got
}

/// The console's command reaches the edge (retried until the subscription has propagated); the
/// cloud's, sent before each of them, never does.
async fn only_the_console_commands(edge: &Session, console: &Session, cloud: &Session) {
    let sub = edge.declare_subscriber(COMMAND).await.unwrap();
    let mut got = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while !got.iter().any(|g: &String| g == "from-console") && Instant::now() < deadline {
        cloud.put(COMMAND, "from-cloud").await.unwrap();
        console.put(COMMAND, "from-console").await.unwrap();
        got.extend(gather(&sub, "from-console", Duration::from_millis(300)).await);
    }
    got.extend(gather(&sub, "never", Duration::from_millis(300)).await);
    assert!(got.iter().any(|g| g == "from-console"), "the console's command did not arrive: {got:?}");
    assert!(!got.iter().any(|g| g == "from-cloud"), "a non-console command got through: {got:?}");
}

async fn replies(session: &Session, key: &str) -> Vec<String> {
    let rx = session.get(key).timeout(Duration::from_millis(800)).await.unwrap();
    let mut out = Vec::new();
    while let Ok(r) = rx.recv_async().await {
        if let Ok(s) = r.result() {
            out.push(String::from_utf8_lossy(&s.payload().to_bytes()).into_owned());
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_authenticated_sessions_connect_and_roles_are_enforced() {
    let port = free_port();
    let hub = zenoh::open(config("hub-secure.json5", port)).await.unwrap();

    // No credentials, or a wrong password: no session (client mode needs its one connection).
    let mut anonymous = config("edge-client.json5", port);
    anonymous.insert_json5("transport/auth/usrpwd", "{}").unwrap();
    assert!(zenoh::open(anonymous).await.is_err(), "an unauthenticated session connected");
    let mut wrong = config("edge-client.json5", port);
    wrong.insert_json5("transport/auth/usrpwd/password", r#""guess""#).unwrap();
    assert!(zenoh::open(wrong).await.is_err(), "a wrong password connected");

    let (edge, console, cloud) = (login("edge", port).await, login("console", port).await, login("cloud", port).await);
    only_the_console_commands(&edge, &console, &cloud).await;

    // An edge pretending to be the planner is refused, on the fleet's key and on an instance's;
    // the cloud's queryables answer.
    let mut queryables = Vec::new();
    for key in [PLAN, INSTANCE_PLAN] {
        for (session, says) in [(&edge, "from-edge"), (&cloud, "from-cloud")] {
            let q = session
                .declare_queryable(key)
                .callback(move |q| {
                    tokio::spawn(async move { drop(q.reply(q.key_expr().clone(), says).await) });
                })
                .await
                .unwrap();
            queryables.push(q);
        }
    }
    let mut answers = Vec::new();
    for key in [PLAN, INSTANCE_PLAN] {
        let mut here = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(10);
        while !here.iter().any(|a: &String| a == "from-cloud") && Instant::now() < deadline {
            here.extend(replies(&console, key).await);
        }
        assert!(here.iter().any(|a| a == "from-cloud"), "the cloud did not answer on {key}: {here:?}");
        answers.extend(here);
    }
    assert!(!answers.iter().any(|a| a == "from-edge"), "an edge answered a plan query: {answers:?}");

    // An edge announcing a cloud instance is not counted; the cloud's announcement is.
    let _fake = edge.liveliness().declare_token("dreamfly/f/_cloud/fake").await.unwrap();
    let _real = cloud.liveliness().declare_token("dreamfly/f/_cloud/real").await.unwrap();
    let mut seen = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while !seen.iter().any(|k: &String| k.ends_with("/real")) && Instant::now() < deadline {
        let rx = console.liveliness().get("dreamfly/f/_cloud/*").timeout(Duration::from_millis(500)).await.unwrap();
        while let Ok(r) = rx.recv_async().await {
            if let Ok(s) = r.result() {
                seen.push(s.key_expr().to_string());
            }
        }
    }
    assert!(seen.iter().any(|k| k.ends_with("/real")), "the cloud's token was not seen: {seen:?}");
    assert!(!seen.iter().any(|k| k.ends_with("/fake")), "an edge's cloud token was seen: {seen:?}");

    for s in [edge, console, cloud, hub] {
        s.close().await.unwrap();
    }
}

/// A CA and a hub certificate for localhost / 127.0.0.1 signed by it, as PEM files in `dir`;
/// returns (ca.pem, hub.pem, hub.key).
fn make_pki(dir: &std::path::Path, name: &str) -> (String, String, String) {
    use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, DnType, IsCa, KeyPair};
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params.distinguished_name.push(DnType::CommonName, format!("{name}-ca"));
    let ca = CertifiedIssuer::self_signed(ca_params, KeyPair::generate().unwrap()).unwrap();
    let hub_key = KeyPair::generate().unwrap();
    let hub = CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()])
        .unwrap()
        .signed_by(&hub_key, &ca)
        .unwrap();
    let write = |file: &str, pem: String| {
        let path = dir.join(format!("{name}-{file}"));
        std::fs::write(&path, pem).unwrap();
        format!("{:?}", path.to_str().unwrap())
    };
    (write("ca.pem", ca.pem()), write("hub.pem", hub.pem()), write("hub.key", hub_key.serialize_pem()))
}

/// A role's client config pointed at the TLS hub, trusting `ca`.
fn tls_client(who: &str, endpoint: &str, ca: &str) -> zenoh::Config {
    let mut c = zenoh::Config::from_file(format!("{ROOT}/config/zenoh/{who}-client.json5")).unwrap();
    c.insert_json5("connect/endpoints", &format!(r#"["{endpoint}"]"#)).unwrap();
    c.insert_json5("transport/link/tls/root_ca_certificate", ca).unwrap();
    c
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_secured_hub_over_tls() {
    let dir = tempfile::tempdir().unwrap();
    let (ca, cert, key) = make_pki(dir.path(), "fleet");
    let (other_ca, _, _) = make_pki(dir.path(), "stranger");
    let port = free_port();
    let mut hub_cfg = config("hub-secure.json5", port);
    hub_cfg.insert_json5("listen/endpoints", &format!(r#"["tls/127.0.0.1:{port}"]"#)).unwrap();
    hub_cfg.insert_json5("transport/link/tls/listen_certificate", &cert).unwrap();
    hub_cfg.insert_json5("transport/link/tls/listen_private_key", &key).unwrap();
    let hub = zenoh::open(hub_cfg).await.unwrap();
    let endpoint = format!("tls/localhost:{port}");

    // Not trusting the hub's CA, or plain TCP to the TLS port: no session.
    assert!(zenoh::open(tls_client("edge", &endpoint, &other_ca)).await.is_err(), "an untrusted CA connected");
    let mut plain = tls_client("edge", &format!("tcp/127.0.0.1:{port}"), &ca);
    plain.insert_json5("transport/link/tls", "{}").unwrap();
    assert!(zenoh::open(plain).await.is_err(), "plain TCP connected to the TLS hub");

    // Trusting it: authentication and the ACL work as over TCP.
    let edge = zenoh::open(tls_client("edge", &endpoint, &ca)).await.unwrap();
    let console = zenoh::open(tls_client("console", &endpoint, &ca)).await.unwrap();
    let cloud = zenoh::open(tls_client("cloud", &endpoint, &ca)).await.unwrap();
    only_the_console_commands(&edge, &console, &cloud).await;
    for s in [edge, console, cloud, hub] {
        s.close().await.unwrap();
    }
}

/// A message over the codec's payload limit is dropped by the receiving transport (it never
/// reassembles it), while one under it arrives; the session stays up.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversize_messages_are_dropped_by_the_transport() {
    use dreamfly_proto::codec::MAX_PAYLOAD_BYTES;
    use dreamfly_proto::transport::ZenohSettings;
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let settings = ZenohSettings { listen: vec![endpoint.clone()], ..ZenohSettings::default() };
    let receiver = zenoh::open(settings.to_config().unwrap()).await.unwrap();
    // The sender is plain Zenoh (its own 1 GiB limit), as a hostile client would be.
    let mut c = zenoh::Config::default();
    c.insert_json5("connect/endpoints", &format!(r#"["{endpoint}"]"#)).unwrap();
    c.insert_json5("listen/endpoints", "[]").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let sender = zenoh::open(c).await.unwrap();
    let sub = receiver.declare_subscriber("dreamfly/f/u1/telemetry").await.unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    sender.put("dreamfly/f/u1/telemetry", vec![1u8; MAX_PAYLOAD_BYTES + 1024 * 1024]).await.unwrap();
    sender.put("dreamfly/f/u1/telemetry", vec![2u8; 1024 * 1024]).await.unwrap();
    let mut sizes = Vec::new();
    while let Ok(Ok(s)) = tokio::time::timeout(Duration::from_secs(3), sub.recv_async()).await {
        sizes.push(s.payload().len());
        if sizes.contains(&(1024 * 1024)) {
            break;
        }
    }
    assert_eq!(sizes, [1024 * 1024], "only the message under the limit arrives");
    for s in [sender, receiver] {
        s.close().await.unwrap();
    }
}
