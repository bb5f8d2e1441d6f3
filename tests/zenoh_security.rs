//! The shipped security configuration (config/zenoh/hub-secure.json5 and the *-client.json5
//! files) on real Zenoh sessions: a hub router with user/password auth and access control,
//! sessions logging in as cloud, console and the edges of uav0 and uav1.
//! - a session without credentials, or with a wrong password, cannot connect at all;
//! - only the console's commands reach an edge (the cloud's and another edge's are dropped at
//!   the hub);
//! - an edge publishes only under its own UAV's keys: uav1's edge cannot speak for uav0 (its
//!   telemetry under uav0's key never arrives) nor read uav0's commands, while uav0's edge asks
//!   its plans and sees the cloud instances;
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

const COMMAND: &str = "dreamfly/f/uav0/command";
const TELEMETRY: &str = "dreamfly/f/uav0/telemetry";
const PLAN: &str = "dreamfly/f/uav0/plan";
/// The same UAV's plan key at one cloud instance.
const INSTANCE_PLAN: &str = "dreamfly/f/uav0/plan/a1";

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

/// What `receiver` gets on `key` while `allowed` and then each of `refused` put there, retried
/// until the allowed message has arrived (the subscription takes a moment to propagate).
async fn only_one_gets_through(receiver: &Session, key: &str, allowed: (&Session, &str), refused: &[(&Session, &str)]) {
    let sub = receiver.declare_subscriber(key).await.unwrap();
    let mut got = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while !got.iter().any(|g: &String| g == allowed.1) && Instant::now() < deadline {
        for (session, says) in refused {
            session.put(key, *says).await.unwrap();
        }
        allowed.0.put(key, allowed.1).await.unwrap();
        got.extend(gather(&sub, allowed.1, Duration::from_millis(300)).await);
    }
    got.extend(gather(&sub, "never", Duration::from_millis(300)).await);
    assert!(got.iter().any(|g| g == allowed.1), "{} did not arrive on {key}: {got:?}", allowed.1);
    for (_, says) in refused {
        assert!(!got.iter().any(|g| g == says), "{says} got through on {key}: {got:?}");
    }
}

/// The console's command reaches the edge; the cloud's, sent before each of them, never does.
async fn only_the_console_commands(edge: &Session, console: &Session, cloud: &Session) {
    only_one_gets_through(edge, COMMAND, (console, "from-console"), &[(cloud, "from-cloud")]).await;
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
    let mut anonymous = config("uav0-client.json5", port);
    anonymous.insert_json5("transport/auth/usrpwd", "{}").unwrap();
    assert!(zenoh::open(anonymous).await.is_err(), "an unauthenticated session connected");
    let mut wrong = config("uav0-client.json5", port);
    wrong.insert_json5("transport/auth/usrpwd/password", r#""guess""#).unwrap();
    assert!(zenoh::open(wrong).await.is_err(), "a wrong password connected");

    let (edge, console, cloud) = (login("uav0", port).await, login("console", port).await, login("cloud", port).await);
    let other_edge = login("uav1", port).await;
    only_one_gets_through(
        &edge,
        COMMAND,
        (&console, "from-console"),
        &[(&cloud, "from-cloud"), (&other_edge, "from-uav1")],
    )
    .await;

    // Each edge speaks only for its own UAV: uav1's edge putting uav0's telemetry is dropped at
    // the hub, uav0's own arrives; uav1's edge cannot read uav0's commands either.
    only_one_gets_through(&console, TELEMETRY, (&edge, "from-uav0"), &[(&other_edge, "from-uav1")]).await;
    let snoop = other_edge.declare_subscriber(COMMAND).await.unwrap();
    only_the_console_commands(&edge, &console, &cloud).await;
    assert!(gather(&snoop, "from-console", Duration::from_millis(300)).await.is_empty(), "uav1 read uav0's commands");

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
    // uav0's edge asks its own plans and gets the cloud's answer; uav1's edge cannot ask them.
    let mut own = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while !own.iter().any(|a: &String| a == "from-cloud") && Instant::now() < deadline {
        own.extend(replies(&edge, INSTANCE_PLAN).await);
    }
    assert_eq!(own.last().map(String::as_str), Some("from-cloud"), "uav0's edge got no plan: {own:?}");
    assert!(replies(&other_edge, INSTANCE_PLAN).await.is_empty(), "uav1's edge asked uav0's plan");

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
    // An edge sees the cloud instance (it picks one to ask by these tokens), not another edge's.
    let rx = other_edge.liveliness().get("dreamfly/f/_cloud/*").timeout(Duration::from_millis(500)).await.unwrap();
    let mut edge_sees = Vec::new();
    while let Ok(r) = rx.recv_async().await {
        if let Ok(s) = r.result() {
            edge_sees.push(s.key_expr().to_string());
        }
    }
    assert_eq!(edge_sees, ["dreamfly/f/_cloud/real"], "an edge's view of the cloud instances");

    for s in [edge, other_edge, console, cloud, hub] {
        s.close().await.unwrap();
    }
}

/// Site B's router (site-b.json5) bridged to the hub enforces the same per-UAV rules on its own
/// clients: uav1's edge there cannot speak for uav0 at the hub, its own telemetry crosses the
/// bridge, and so do the console's commands to it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bridged_site_enforces_the_same_rules() {
    let (port, port_b) = (free_port(), free_port());
    let hub = zenoh::open(config("hub-secure.json5", port)).await.unwrap();
    let mut site_b_cfg = config("hub-secure.json5", port_b);
    let site_b_file = zenoh::Config::from_file(format!("{ROOT}/config/zenoh/site-b.json5")).unwrap();
    site_b_cfg.insert_json5("access_control", &site_b_file.get_json("access_control").unwrap()).unwrap();
    site_b_cfg.insert_json5("id", r#""b5eaf1ee70ab""#).unwrap();
    site_b_cfg.insert_json5("connect/endpoints", &format!(r#"["tcp/127.0.0.1:{port}"]"#)).unwrap();
    let site_b = zenoh::open(site_b_cfg).await.unwrap();
    let (console, edge_a) = (login("console", port).await, login("uav0", port).await);
    let edge_b = login("uav1", port_b).await;
    only_one_gets_through(&console, TELEMETRY, (&edge_a, "from-uav0"), &[(&edge_b, "from-uav1")]).await;
    only_one_gets_through(&console, "dreamfly/f/uav1/telemetry", (&edge_b, "uav1-own"), &[]).await;
    only_one_gets_through(&edge_b, "dreamfly/f/uav1/command", (&console, "to-uav1"), &[(&edge_a, "uav0-to-uav1")])
        .await;
    for s in [edge_a, edge_b, console, site_b, hub] {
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
    assert!(zenoh::open(tls_client("uav0", &endpoint, &other_ca)).await.is_err(), "an untrusted CA connected");
    let mut plain = tls_client("uav0", &format!("tcp/127.0.0.1:{port}"), &ca);
    plain.insert_json5("transport/link/tls", "{}").unwrap();
    assert!(zenoh::open(plain).await.is_err(), "plain TCP connected to the TLS hub");

    // Trusting it: authentication and the ACL work as over TCP.
    let edge = zenoh::open(tls_client("uav0", &endpoint, &ca)).await.unwrap();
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

/// The shipped hub configs carry exactly the rules `dreamfly hub-acl` makes from users.txt (one
/// per edge user), so adding a UAV without regenerating them fails here, not in the field.
#[test]
fn shipped_hub_configs_are_in_step_with_the_users_file() {
    let hub_acl = |extra: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_dreamfly"))
            .args(["hub-acl", "--users", &format!("{ROOT}/config/zenoh/users.txt")])
            .args(extra)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    let hub = zenoh::Config::from_file(format!("{ROOT}/config/zenoh/hub-secure.json5")).unwrap();
    let hub_id: String = serde_json::from_str(&hub.get_json("id").unwrap()).unwrap();
    for (file, generated) in
        [("hub-secure.json5", hub_acl(&[])), ("site-b.json5", hub_acl(&["--upstream-hub", &hub_id]))]
    {
        let text = std::fs::read_to_string(format!("{ROOT}/config/zenoh/{file}")).unwrap();
        assert!(text.contains(&generated), "{file}'s access_control is not `dreamfly hub-acl`'s output:\n{generated}");
    }
    let users = std::fs::read_to_string(format!("{ROOT}/config/zenoh/users.txt")).unwrap();
    for user in users.lines().filter_map(|l| l.split_once(':')).map(|(u, _)| u) {
        if !["cloud", "console", "hub"].contains(&user) {
            let client = format!("{ROOT}/config/zenoh/{user}-client.json5");
            assert!(std::path::Path::new(&client).exists(), "no client config for edge user {user}");
        }
    }
}
