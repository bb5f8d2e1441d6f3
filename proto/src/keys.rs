//! Key expressions, built only here: `dreamfly/<fleet>/<uav>/<topic>`.
//!
//! Fleet and UAV names are single key chunks, so they may not contain `/` or any of Zenoh's
//! wildcard and special characters; [`validate_name`] is the one gate for that.

use std::fmt;
use std::str::FromStr;

/// First chunk of every DreamFly key, so the protocol can share a Zenoh network with others.
pub const ROOT: &str = "dreamfly";
/// Longest fleet, UAV, episode or instance name, in bytes.
pub const MAX_NAME_LEN: usize = 64;

/// The five per-UAV topics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    /// Queryable, served by the cloud: request = observation, reply = plan.
    Plan,
    /// Cloud → console, one per decision.
    Event,
    /// Edge → console.
    Telemetry,
    /// Edge → console, JPEG frames.
    Camera,
    /// Console → edge, operator commands.
    Command,
}

impl Topic {
    /// Every topic, for parsing and tests.
    pub const ALL: [Topic; 5] = [Topic::Plan, Topic::Event, Topic::Telemetry, Topic::Camera, Topic::Command];

    /// The key chunk, e.g. `"telemetry"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Topic::Plan => "plan",
            Topic::Event => "event",
            Topic::Telemetry => "telemetry",
            Topic::Camera => "camera",
            Topic::Command => "command",
        }
    }
}

impl fmt::Display for Topic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Topic {
    type Err = KeyError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Topic::ALL.into_iter().find(|t| t.as_str() == s).ok_or_else(|| KeyError::UnknownTopic(s.to_string()))
    }
}

/// Why a name or key is refused: it would not be one plain chunk, or is not a DreamFly key.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    /// An empty name (it would make an empty chunk, `a//b`).
    #[error("name is empty")]
    Empty,
    /// Longer than [`MAX_NAME_LEN`]; carries the length.
    #[error("name of {0} bytes exceeds {MAX_NAME_LEN}")]
    TooLong(usize),
    /// A byte outside `[A-Za-z0-9_.-]`, which could split the chunk or act as a wildcard.
    #[error("name {0:?} may only use ASCII letters, digits, '-', '_' and '.'")]
    BadChar(String),
    /// A last chunk that is none of the five [`Topic`]s.
    #[error("unknown topic {0:?}")]
    UnknownTopic(String),
    /// A key not of the form `dreamfly/<fleet>/<uav>/<topic>` (wrong root or chunk count, bad name).
    #[error("key {0:?} is not dreamfly/<fleet>/<uav>/<topic>")]
    NotDreamfly(String),
}

/// Checks that a fleet, UAV or episode name is one plain key chunk.
pub fn validate_name(name: &str) -> Result<(), KeyError> {
    if name.is_empty() {
        return Err(KeyError::Empty);
    }
    if name.len() > MAX_NAME_LEN {
        return Err(KeyError::TooLong(name.len()));
    }
    if !name.bytes().all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b)) {
        return Err(KeyError::BadChar(name.to_string()));
    }
    Ok(())
}

/// One UAV's place in the key space.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct UavKey {
    /// The fleet name, a valid chunk.
    pub fleet: String,
    /// The UAV name, a valid chunk.
    pub uav: String,
}

impl UavKey {
    /// Checks both names with [`validate_name`]; the fields are public, but only a key built
    /// here or by [`UavKey::parse`] is known to be valid.
    pub fn new(fleet: &str, uav: &str) -> Result<Self, KeyError> {
        validate_name(fleet)?;
        validate_name(uav)?;
        Ok(UavKey { fleet: fleet.to_string(), uav: uav.to_string() })
    }

    /// `dreamfly/<fleet>/<uav>/<topic>`.
    pub fn key(&self, topic: Topic) -> String {
        format!("{ROOT}/{}/{}/{topic}", self.fleet, self.uav)
    }

    /// Splits a concrete key back into its UAV and topic.
    pub fn parse(key: &str) -> Result<(UavKey, Topic), KeyError> {
        let not = || KeyError::NotDreamfly(key.to_string());
        let mut parts = key.split('/');
        let (Some(ROOT), Some(fleet), Some(uav), Some(topic), None) =
            (parts.next(), parts.next(), parts.next(), parts.next(), parts.next())
        else {
            return Err(not());
        };
        Ok((UavKey::new(fleet, uav).map_err(|_| not())?, topic.parse()?))
    }
}

impl UavKey {
    /// `dreamfly/<fleet>/<uav>/plan/<instance>`: this UAV's plan queries to one cloud instance
    /// only (the instance's name as in its liveliness token), so instances share a fleet
    /// instead of each planning every request.
    pub fn instance_plan(&self, instance: &str) -> Result<String, KeyError> {
        validate_name(instance)?;
        Ok(format!("{}/{instance}", self.key(Topic::Plan)))
    }

    /// The UAV a plan query was sent for: on the fleet's shared key (`…/<uav>/plan`) or on one
    /// instance's (`…/<uav>/plan/<instance>`).
    pub fn parse_plan(key: &str) -> Result<UavKey, KeyError> {
        let shared = match key.splitn(6, '/').collect::<Vec<_>>()[..] {
            [_, _, _, "plan", instance] if validate_name(instance).is_ok() => &key[..key.len() - instance.len() - 1],
            _ => key,
        };
        match UavKey::parse(shared)? {
            (uav, Topic::Plan) => Ok(uav),
            _ => Err(KeyError::NotDreamfly(key.to_string())),
        }
    }
}

/// `dreamfly/<fleet>/*/plan/<instance>`: the queryable of one cloud instance, answering the
/// UAVs that picked it.
pub fn fleet_instance_plan(fleet: &str, instance: &str) -> Result<String, KeyError> {
    validate_name(instance)?;
    Ok(format!("{}/{instance}", fleet_topic(fleet, Topic::Plan)?))
}

/// The instance named by a cloud liveliness token `dreamfly/<fleet>/_cloud/<instance>`.
pub fn cloud_instance_of<'a>(token: &'a str, fleet: &str) -> Option<&'a str> {
    let instance = token.strip_prefix(ROOT)?.strip_prefix('/')?.strip_prefix(fleet)?.strip_prefix("/_cloud/")?;
    validate_name(instance).ok().map(|_| instance)
}

/// `dreamfly/<fleet>/*/<topic>`: one topic of every UAV in a fleet (the cloud's queryable).
pub fn fleet_topic(fleet: &str, topic: Topic) -> Result<String, KeyError> {
    validate_name(fleet)?;
    Ok(format!("{ROOT}/{fleet}/*/{topic}"))
}

/// `dreamfly/<fleet>/_cloud/<instance>`: the liveliness token of one cloud instance (the
/// `_cloud` chunk cannot clash with a UAV topic key, which has four chunks).
pub fn cloud_liveliness(fleet: &str, instance: &str) -> Result<String, KeyError> {
    validate_name(fleet)?;
    validate_name(instance)?;
    Ok(format!("{ROOT}/{fleet}/_cloud/{instance}"))
}

/// `dreamfly/<fleet>/_cloud/*`: every live cloud instance of a fleet.
pub fn cloud_liveliness_all(fleet: &str) -> Result<String, KeyError> {
    validate_name(fleet)?;
    Ok(format!("{ROOT}/{fleet}/_cloud/*"))
}

/// `dreamfly/<fleet>/**`: everything in a fleet (the console's subscription).
pub fn fleet_all(fleet: &str) -> Result<String, KeyError> {
    validate_name(fleet)?;
    Ok(format!("{ROOT}/{fleet}/**"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builds_and_parses_every_topic() {
        let k = UavKey::new("fleet-a", "uav_07").unwrap();
        for t in Topic::ALL {
            let s = k.key(t);
            assert_eq!(s, format!("dreamfly/fleet-a/uav_07/{}", t.as_str()));
            assert_eq!(UavKey::parse(&s).unwrap(), (k.clone(), t));
        }
        assert_eq!(fleet_topic("f", Topic::Plan).unwrap(), "dreamfly/f/*/plan");
        assert_eq!(fleet_all("f").unwrap(), "dreamfly/f/**");
    }

    #[test]
    fn rejects_names_that_would_change_the_key() {
        for bad in ["", "a/b", "*", "**", "a$b", "x?y", "a#b", "sp ace", "é"] {
            assert!(UavKey::new("f", bad).is_err(), "{bad:?}");
        }
        assert!(validate_name(&"a".repeat(65)).is_err());
        assert!(UavKey::parse("dreamfly/f/u/plan/extra").is_err());
        assert!(UavKey::parse("other/f/u/plan").is_err());
        assert!(matches!(UavKey::parse("dreamfly/f/u/nope"), Err(KeyError::UnknownTopic(_))));
    }

    #[test]
    fn one_instance_has_its_own_plan_key() {
        let k = UavKey::new("f", "u1").unwrap();
        let key = k.instance_plan("a1b2").unwrap();
        assert_eq!(key, "dreamfly/f/u1/plan/a1b2");
        assert_eq!(fleet_instance_plan("f", "a1b2").unwrap(), "dreamfly/f/*/plan/a1b2");
        assert_eq!(UavKey::parse_plan(&key).unwrap(), k);
        assert_eq!(UavKey::parse_plan("dreamfly/f/u1/plan").unwrap(), k);
        for bad in ["dreamfly/f/u1/event", "dreamfly/f/u1/event/a1", "dreamfly/f/u1/plan/a/b", "dreamfly/f/plan"] {
            assert!(UavKey::parse_plan(bad).is_err(), "{bad}");
        }
        assert!(k.instance_plan("a*").is_err());
        let named_plan = UavKey::new("f", "plan").unwrap();
        assert_eq!(UavKey::parse_plan(&named_plan.instance_plan("i").unwrap()).unwrap(), named_plan);
        assert_eq!(UavKey::parse_plan("dreamfly/f/plan/plan").unwrap(), named_plan);
        let token = cloud_liveliness("f", "a1b2").unwrap();
        assert_eq!(cloud_instance_of(&token, "f"), Some("a1b2"));
        assert_eq!(cloud_instance_of(&token, "g"), None);
        assert_eq!(cloud_instance_of("dreamfly/f/_cloud/a/b", "f"), None);
    }
}
