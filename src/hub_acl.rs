//! `dreamfly hub-acl`: the access control of a fleet's hub, from its users file.
//!
//! Zenoh's rules name key expressions, not "the caller's own UAV", so per-UAV authority is one
//! rule per edge user: everything is denied unless allowed, `cloud` and `console` may write
//! anything under `dreamfly/` but what only the other may (commands; plan answers and cloud
//! tokens), `hub` (another site's router, which enforces the same rules on its own clients) is
//! trusted, and every other user is the edge of the UAV of that name: it may publish, subscribe,
//! query and hold tokens only under `dreamfly/<fleet>/<its uav>/`, and watch the cloud
//! instances' tokens. A user added to the file without regenerating the rules may do nothing.
//! A site's router that connects to the hub trusts it by its Zenoh id (`--upstream-hub`).

use anyhow::{Context, Result, bail};
use clap::Args;
use dreamfly_proto::keys::validate_name;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct HubAclArgs {
    /// The hub's usrpwd dictionary (`user:password` per line), e.g. config/zenoh/users.txt.
    #[arg(long)]
    users: PathBuf,
    /// For a site's router that connects to the fleet's hub: the hub's Zenoh id (its config's
    /// `id`). The hub is trusted like user `hub`; it has to be named by id because a router
    /// learns no user name for a link it opened itself.
    #[arg(long)]
    upstream_hub: Option<String>,
}

/// The users with a role of their own; every other user is an edge named after its UAV.
const ROLES: [&str; 3] = ["cloud", "console", "hub"];

const EVERY_MESSAGE: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
];

pub fn run(a: HubAclArgs) -> Result<()> {
    let users = read_users(&a.users)?;
    let acl = access_control(&users, a.upstream_hub.as_deref())?;
    print!("{}", render(&acl));
    Ok(())
}

/// `access_control: {...}` as it sits in a hub config: one rule, subject or policy a line.
pub fn render(acl: &Value) -> String {
    let mut out = String::from("  access_control: {\n");
    for key in ["enabled", "default_permission"] {
        out += &format!("    {key}: {},\n", acl[key]);
    }
    for key in ["rules", "subjects", "policies"] {
        out += &format!("    {key}: [\n");
        for item in acl[key].as_array().into_iter().flatten() {
            out += &format!("      {item},\n");
        }
        out += "    ],\n";
    }
    out + "  },\n"
}

/// The user names of a usrpwd dictionary, in file order, read the way Zenoh reads it (blank
/// lines skipped, `user:password`, both trimmed and non-empty).
pub fn read_users(path: &Path) -> Result<Vec<String>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read users file {}", path.display()))?;
    let mut users = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let Some((user, password)) = line.split_once(':') else {
            bail!("{}:{}: expected `user:password`", path.display(), n + 1);
        };
        let user = user.trim();
        if user.is_empty() || password.trim().is_empty() {
            bail!("{}:{}: empty user or password", path.display(), n + 1);
        }
        if users.iter().any(|u| u == user) {
            bail!("{}:{}: user {user:?} appears twice", path.display(), n + 1);
        }
        users.push(user.to_string());
    }
    Ok(users)
}

fn rule(id: &str, permission: &str, flows: &[&str], messages: &[&str], key_exprs: &[String]) -> Value {
    json!({ "id": id, "permission": permission, "flows": flows, "messages": messages, "key_exprs": key_exprs })
}

/// The `access_control` section of a hub's Zenoh config for these users, trusting the router
/// with Zenoh id `upstream_hub` as another site's hub.
pub fn access_control(users: &[String], upstream_hub: Option<&str>) -> Result<Value> {
    let missing: Vec<&str> = ROLES.iter().copied().filter(|r| !users.iter().any(|u| u == r)).collect();
    if !missing.is_empty() {
        bail!("the users file has no {} (every hub needs cloud, console and hub)", missing.join(", "));
    }
    let edges: Vec<&str> = users.iter().map(String::as_str).filter(|u| !ROLES.contains(u)).collect();
    for uav in &edges {
        validate_name(uav).with_context(|| {
            format!(
                "user {uav:?} is not a UAV name (every user but cloud, console and hub is the edge of the UAV it names)"
            )
        })?;
    }
    let all = &EVERY_MESSAGE[..];
    let under = |k: &str| vec![k.to_string()];
    let mut rules = vec![
        rule("write-any", "allow", &["ingress"], all, &under("dreamfly/**")),
        rule("read-any", "allow", &["egress"], all, &under("dreamfly/**")),
        rule("bridge", "allow", &["ingress", "egress"], all, &under("**")),
        rule("no-commands", "deny", &["ingress"], &["put", "delete"], &under("dreamfly/*/*/command")),
        rule("no-planning", "deny", &["ingress"], &["declare_queryable", "reply"], &under("dreamfly/*/*/plan/**")),
        rule("no-cloud-tokens", "deny", &["ingress"], &["liveliness_token"], &under("dreamfly/*/_cloud/**")),
        rule(
            "watch-cloud-instances",
            "allow",
            &["ingress"],
            &["declare_liveliness_subscriber", "liveliness_query"],
            &under("dreamfly/*/_cloud/**"),
        ),
        rule("hear-cloud-instances", "allow", &["egress"], all, &under("dreamfly/*/_cloud/**")),
    ];
    let mut subjects: Vec<Value> = ROLES.iter().map(|r| json!({ "id": r, "usernames": [r] })).collect();
    let mut bridged = vec!["hub".to_string()];
    if let Some(zid) = upstream_hub {
        zid.parse::<zenoh::session::ZenohId>()
            .map_err(|e| anyhow::anyhow!("--upstream-hub {zid:?}: not a Zenoh id: {e}"))?;
        subjects.push(json!({ "id": "upstream-hub", "zids": [zid] }));
        bridged.push("upstream-hub".to_string());
    }
    let edge_subjects: Vec<String> = edges.iter().map(|u| format!("uav-{u}")).collect();
    let with_edges = |role: &str| [&[role.to_string()][..], &edge_subjects[..]].concat();
    let mut policies = vec![
        json!({ "rules": ["write-any", "read-any"], "subjects": ["cloud", "console"] }),
        json!({ "rules": ["bridge"], "subjects": bridged }),
        json!({ "rules": ["no-commands"], "subjects": with_edges("cloud") }),
        json!({ "rules": ["no-planning", "no-cloud-tokens"], "subjects": with_edges("console") }),
    ];
    if !edges.is_empty() {
        policies.push(json!({ "rules": ["watch-cloud-instances", "hear-cloud-instances"], "subjects": edge_subjects }));
    }
    for (uav, subject) in edges.iter().zip(&edge_subjects) {
        let own = format!("own-{uav}");
        rules.push(rule(&own, "allow", &["ingress", "egress"], all, &under(&format!("dreamfly/*/{uav}/**"))));
        subjects.push(json!({ "id": subject, "usernames": [uav] }));
        policies.push(json!({ "rules": [own], "subjects": [subject] }));
    }
    Ok(json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn every_edge_user_gets_its_own_keys_only() {
        let acl = access_control(&names(&["cloud", "console", "hub", "uav0", "uav1"]), Some("a1b2")).unwrap();
        let rules = acl["rules"].as_array().unwrap();
        let own: Vec<&str> = rules
            .iter()
            .filter(|r| r["id"].as_str().unwrap().starts_with("own-"))
            .map(|r| r["key_exprs"][0].as_str().unwrap())
            .collect();
        assert_eq!(own, ["dreamfly/*/uav0/**", "dreamfly/*/uav1/**"]);
        assert_eq!(acl["default_permission"], "deny");
        assert_eq!(acl["subjects"][3], json!({ "id": "upstream-hub", "zids": ["a1b2"] }));
        // The result is a config Zenoh accepts.
        let mut c = zenoh::Config::default();
        c.insert_json5("access_control", &acl.to_string()).unwrap();
    }

    #[test]
    fn a_hub_without_its_roles_or_with_a_bad_uav_name_is_refused() {
        let e = access_control(&names(&["cloud", "uav0"]), None).unwrap_err().to_string();
        assert!(e.contains("console, hub"), "{e}");
        let e = access_control(&names(&["cloud", "console", "hub", "a/b"]), None).unwrap_err();
        assert!(format!("{e:#}").contains("not a UAV name"), "{e:#}");
        let e = access_control(&names(&["cloud", "console", "hub"]), Some("not-hex")).unwrap_err();
        assert!(e.to_string().contains("not a Zenoh id"), "{e}");
    }

    #[test]
    fn users_are_read_as_zenoh_reads_them() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("users.txt");
        std::fs::write(&path, "cloud:a\n\n  uav0 : b \n").unwrap();
        assert_eq!(read_users(&path).unwrap(), ["cloud", "uav0"]);
        std::fs::write(&path, "cloud:a\nnopassword\n").unwrap();
        assert!(read_users(&path).unwrap_err().to_string().contains(":2: expected"));
        std::fs::write(&path, "cloud:a\ncloud:b\n").unwrap();
        assert!(read_users(&path).unwrap_err().to_string().contains("twice"));
    }
}
