//! Sealed memory snapshots: the memory M_<t travels through the edge between decisions, so the
//! cloud authenticates what it hands out and takes back.
//!
//! A sealed snapshot is `DFS1 | key id (4 bytes) | HMAC-SHA256 tag (32) | body`. The tag covers
//! the fleet, UAV, episode and the step the memory is for, as well as the body, so a snapshot is
//! good for exactly one request: this UAV's next step of this episode in this fleet. A flipped
//! bit, another UAV's or episode's memory, an older step's, or one made by a cloud without the
//! key is refused before a byte of it is decoded.
//!
//! Keys live in a file, one 32-byte key per line in hex. The first line seals; every line opens.
//! Rotation without breaking in-flight episodes: put a new key on the first line, restart the
//! instances one by one, and remove the old line once the longest episode has ended. Every
//! instance serving a fleet needs the same file (a cloud that takes over an episode must open
//! its snapshots).

use hmac::{Hmac, Mac};
use sha2::{Digest, Sha256};
use std::io::Write;
use std::path::Path;

const MAGIC: &[u8; 4] = b"DFS1";
const ID_BYTES: usize = 4;
const TAG_BYTES: usize = 32;
/// Bytes a seal adds to a snapshot.
pub const SEAL_BYTES: usize = MAGIC.len() + ID_BYTES + TAG_BYTES;
/// Bytes of one key.
pub const KEY_BYTES: usize = 32;
const DOMAIN: &[u8] = b"dreamfly memory snapshot v1\0";

/// One key and the id a sealed snapshot names it by (a hash of the key, so the id says
/// nothing about the key).
#[derive(Clone)]
struct Key {
    id: [u8; ID_BYTES],
    secret: [u8; KEY_BYTES],
}

impl Key {
    fn new(secret: [u8; KEY_BYTES]) -> Key {
        let digest = Sha256::new().chain_update(b"dreamfly snapshot key id\0").chain_update(secret).finalize();
        let mut id = [0u8; ID_BYTES];
        id.copy_from_slice(&digest[..ID_BYTES]);
        Key { id, secret }
    }
}

/// What a snapshot is for: the request that may present it.
#[derive(Debug, Clone, Copy)]
pub struct Binding<'a> {
    /// The UAV whose memory it is.
    pub uav: &'a str,
    /// Its episode.
    pub episode: &'a str,
    /// The step of the request that carries it (the memory's t).
    pub step: u32,
}

/// Why a sealed snapshot was not opened.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SealError {
    /// Too short, or not starting with the seal's magic: not a sealed snapshot at all.
    #[error("memory snapshot is not sealed by a DreamFly cloud")]
    NotSealed,
    /// Sealed with a key this cloud does not hold.
    #[error(
        "memory snapshot sealed with key {0}, which this cloud does not hold (another fleet's cloud, or a key rotated out)"
    )]
    UnknownKey(String),
    /// The tag does not match: another UAV's, episode's or step's memory, or altered.
    #[error("memory snapshot is not this UAV's, episode's or step's, or it was altered")]
    Mismatch,
}

/// Why the key file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum KeyFileError {
    /// Reading, creating or writing the file failed.
    #[error("snapshot keys {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// A line is not 64 hex digits.
    #[error("snapshot keys {path}, line {line}: {reason}")]
    Malformed {
        /// The file.
        path: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong with it.
        reason: String,
    },
    /// The file holds no key.
    #[error("snapshot keys {0}: no key (one 64-hex-digit key per line; the first seals)")]
    Empty(String),
    /// The OS random source failed while making a key.
    #[error("cannot make a snapshot key: {0}")]
    Random(#[from] getrandom::Error),
}

/// Seals and opens one fleet's snapshots.
#[derive(Clone)]
pub struct SnapshotSeal {
    fleet: String,
    /// `keys[0]` seals; all open. Never empty.
    keys: Vec<Key>,
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn random_key() -> Result<[u8; KEY_BYTES], getrandom::Error> {
    let mut k = [0u8; KEY_BYTES];
    getrandom::fill(&mut k)?;
    Ok(k)
}

/// A fresh key as a key-file line.
pub fn new_key_line() -> Result<String, getrandom::Error> {
    Ok(hex(&random_key()?))
}

fn parse_keys(text: &str, path: &str) -> Result<Vec<Key>, KeyFileError> {
    let mut keys = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or_default().trim();
        if line.is_empty() {
            continue;
        }
        let bad = |reason: String| KeyFileError::Malformed { path: path.into(), line: i + 1, reason };
        if line.len() != 2 * KEY_BYTES || !line.is_ascii() {
            return Err(bad(format!("{} characters, a key is {} hex digits", line.chars().count(), 2 * KEY_BYTES)));
        }
        let mut secret = [0u8; KEY_BYTES];
        for (j, b) in secret.iter_mut().enumerate() {
            *b = u8::from_str_radix(&line[2 * j..2 * j + 2], 16).map_err(|_| bad("not hexadecimal".into()))?;
        }
        keys.push(Key::new(secret));
    }
    if keys.is_empty() {
        return Err(KeyFileError::Empty(path.into()));
    }
    Ok(keys)
}

impl SnapshotSeal {
    /// A seal with one fresh random key: for a cloud that lives inside one process (the demo,
    /// benchmarks, evaluation), whose snapshots no other process needs to open.
    pub fn ephemeral(fleet: &str) -> Result<SnapshotSeal, getrandom::Error> {
        Ok(SnapshotSeal::with_key(fleet, random_key()?))
    }

    /// A seal with one given key (instances that share a key by other means than a file).
    pub fn with_key(fleet: &str, secret: [u8; KEY_BYTES]) -> SnapshotSeal {
        SnapshotSeal { fleet: fleet.into(), keys: vec![Key::new(secret)] }
    }

    /// The keys in `path` (see the module doc). A missing file is created with one fresh key,
    /// readable by this user only, so a first start needs no setup and a restart keeps the key;
    /// two instances starting together end up with the same one.
    pub fn from_file(fleet: &str, path: &Path) -> Result<(SnapshotSeal, bool), KeyFileError> {
        let shown = path.display().to_string();
        let io = |source| KeyFileError::Io { path: shown.clone(), source };
        let (text, created) = match std::fs::read_to_string(path) {
            Ok(text) => (text, false),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                // Read back what is in place: ours, or a concurrent creator's.
                let created = create_key_file(path).map_err(io)?;
                (std::fs::read_to_string(path).map_err(io)?, created)
            }
            Err(e) => return Err(io(e)),
        };
        Ok((SnapshotSeal { fleet: fleet.into(), keys: parse_keys(&text, &shown)? }, created))
    }

    fn tag(&self, key: &Key, at: Binding<'_>, body: &[u8]) -> Hmac<Sha256> {
        // new_from_slice accepts a key of any length; ours is always 32 bytes.
        let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(&key.secret).expect("HMAC takes any key length");
        mac.update(DOMAIN);
        for part in [self.fleet.as_bytes(), at.uav.as_bytes(), at.episode.as_bytes()] {
            mac.update(&(part.len() as u32).to_be_bytes());
            mac.update(part);
        }
        mac.update(&at.step.to_be_bytes());
        mac.update(body);
        mac
    }

    /// `body` sealed for the request `at`.
    pub fn seal(&self, at: Binding<'_>, body: &[u8]) -> Vec<u8> {
        let key = &self.keys[0];
        let tag = self.tag(key, at, body).finalize().into_bytes();
        let mut out = Vec::with_capacity(SEAL_BYTES + body.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&key.id);
        out.extend_from_slice(&tag);
        out.extend_from_slice(body);
        out
    }

    /// The body of a snapshot sealed for the request `at`, checked in constant time.
    pub fn open<'a>(&self, at: Binding<'_>, sealed: &'a [u8]) -> Result<&'a [u8], SealError> {
        if sealed.len() < SEAL_BYTES || !sealed.starts_with(MAGIC) {
            return Err(SealError::NotSealed);
        }
        let (id, rest) = sealed[MAGIC.len()..].split_at(ID_BYTES);
        let (tag, body) = rest.split_at(TAG_BYTES);
        let key = self.keys.iter().find(|k| k.id == id).ok_or_else(|| SealError::UnknownKey(hex(id)))?;
        self.tag(key, at, body).verify_slice(tag).map_err(|_| SealError::Mismatch)?;
        Ok(body)
    }
}

/// Writes a one-key file next to `path` and links it into place, so a reader never sees half a
/// key and a concurrent creator's file wins intact. Returns whether this call created it.
fn create_key_file(path: &Path) -> std::io::Result<bool> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let line = new_key_line().map_err(std::io::Error::other)?;
    let tmp = path.with_extension(format!("new-{}", std::process::id()));
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut opts, 0o600);
    let mut f = opts.open(&tmp)?;
    writeln!(f, "# DreamFly memory snapshot keys: the first line seals, every line opens.")?;
    writeln!(f, "{line}")?;
    f.sync_all()?;
    drop(f);
    let linked = std::fs::hard_link(&tmp, path);
    std::fs::remove_file(&tmp)?;
    match linked {
        Ok(()) => Ok(true),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(false),
        Err(e) => Err(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const AT: Binding<'static> = Binding { uav: "uav0", episode: "ep-1", step: 7 };

    fn seal() -> SnapshotSeal {
        SnapshotSeal::ephemeral("fleet0").unwrap()
    }

    #[test]
    fn opens_only_for_the_request_it_was_sealed_for() {
        let s = seal();
        let sealed = s.seal(AT, b"memory");
        assert_eq!(s.open(AT, &sealed), Ok(&b"memory"[..]));
        for other in [
            Binding { uav: "uav1", ..AT },
            Binding { episode: "ep-2", ..AT },
            Binding { step: 6, ..AT },
            Binding { step: 8, ..AT },
        ] {
            assert_eq!(s.open(other, &sealed), Err(SealError::Mismatch), "{other:?}");
        }
        let other_fleet = SnapshotSeal { fleet: "fleet1".into(), ..s.clone() };
        assert_eq!(other_fleet.open(AT, &sealed), Err(SealError::Mismatch));
        assert!(matches!(seal().open(AT, &sealed), Err(SealError::UnknownKey(_))), "another cloud's key");
        assert_eq!(s.open(AT, b"memory"), Err(SealError::NotSealed));
        assert_eq!(s.open(AT, &sealed[..SEAL_BYTES - 1]), Err(SealError::NotSealed));
    }

    #[test]
    fn fields_cannot_be_shifted_between_uav_and_episode() {
        let s = seal();
        let sealed = s.seal(Binding { uav: "ab", episode: "c", step: 1 }, b"m");
        assert_eq!(s.open(Binding { uav: "a", episode: "bc", step: 1 }, &sealed), Err(SealError::Mismatch));
    }

    proptest! {
        #[test]
        fn every_single_bit_flip_is_refused(body in proptest::collection::vec(any::<u8>(), 0..64), bit in 0usize..1024) {
            let s = seal();
            let mut sealed = s.seal(AT, &body);
            let bit = bit % (sealed.len() * 8);
            sealed[bit / 8] ^= 1 << (bit % 8);
            prop_assert!(s.open(AT, &sealed).is_err());
        }

        /// Any change to a sealed snapshot (cut, flipped, inserted, removed, repeated) is
        /// refused; one that leaves the bytes as they were opens.
        #[test]
        fn fuzz_sealed_snapshots(body in proptest::collection::vec(any::<u8>(), 0..256), changes in dreamfly_proto::fuzz::mutations()) {
            let s = seal();
            let sealed = s.seal(AT, &body);
            let mutated = dreamfly_proto::fuzz::apply(&sealed, &changes);
            prop_assert_eq!(s.open(AT, &mutated).is_ok(), mutated == sealed);
        }
    }

    #[test]
    fn rotation_opens_old_snapshots_and_seals_with_the_new_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keys/snapshot-keys");
        let (old, created) = SnapshotSeal::from_file("f", &path).unwrap();
        assert!(created);
        let (again, created) = SnapshotSeal::from_file("f", &path).unwrap();
        assert!(!created, "a restart keeps the key");
        let sealed_old = old.seal(AT, b"m");
        assert_eq!(again.open(AT, &sealed_old), Ok(&b"m"[..]));
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o600);
        }
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, format!("{}\n{text}", new_key_line().unwrap())).unwrap();
        let (rotated, _) = SnapshotSeal::from_file("f", &path).unwrap();
        assert_eq!(rotated.open(AT, &sealed_old), Ok(&b"m"[..]), "in-flight episodes keep flying");
        let sealed_new = rotated.seal(AT, b"m");
        assert!(matches!(old.open(AT, &sealed_new), Err(SealError::UnknownKey(_))), "sealed with the new key");
    }

    #[test]
    fn a_bad_key_file_names_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("k");
        std::fs::write(&path, format!("# comment\n{}\nnot-a-key\n", new_key_line().unwrap())).unwrap();
        let e = SnapshotSeal::from_file("f", &path).err().unwrap().to_string();
        assert!(e.contains("line 3"), "{e}");
        std::fs::write(&path, "# nothing\n").unwrap();
        assert!(matches!(SnapshotSeal::from_file("f", &path), Err(KeyFileError::Empty(_))));
        std::fs::write(&path, "zz".repeat(32)).unwrap();
        assert!(SnapshotSeal::from_file("f", &path).err().unwrap().to_string().contains("not hexadecimal"));
    }
}
