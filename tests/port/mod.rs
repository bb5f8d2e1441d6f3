//! Loopback ports for the end-to-end tests, taken below the kernel's ephemeral range.
//!
//! A port from `bind("127.0.0.1:0")` comes from the ephemeral range and is released before the
//! process under test binds it; in that gap any outgoing connection (zenoh's own, another test's)
//! may be handed the same port, and CI failed once on exactly that ("Address already in use").
//! Linux never hands out ports below 32768 as ephemeral ones by default, and a counter keeps the
//! tests of one binary on different ports.

use std::net::{TcpListener, UdpSocket};
use std::sync::atomic::{AtomicU16, Ordering};

const FIRST: u16 = 20_000;
const SPAN: u16 = 12_000;
static NEXT: AtomicU16 = AtomicU16::new(0);

/// A loopback port, free for TCP and UDP now, that no other test here will be given.
pub fn free_port() -> u16 {
    // Binaries start apart, so one left running by an earlier test binary is not met again.
    let start = (std::process::id() % 97) as u16 * 120;
    for _ in 0..SPAN {
        let port = FIRST + (start + NEXT.fetch_add(1, Ordering::Relaxed) % SPAN) % SPAN;
        if TcpListener::bind(("127.0.0.1", port)).is_ok() && UdpSocket::bind(("127.0.0.1", port)).is_ok() {
            return port;
        }
    }
    panic!("no free loopback port in {FIRST}..{}", FIRST + SPAN)
}
