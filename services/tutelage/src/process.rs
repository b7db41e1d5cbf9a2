//! Child processes of the `tutelage` binary and the files they share: where the binary is,
//! how a child is asked to stop, whether an endpoint is up, and a fresh scratch directory.
//! `up`, the benchmarks and the cross-process tests use these instead of their own.

use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Where the `tutelage` binary is, for starting children.
pub fn exe() -> PathBuf {
    std::env::current_exe().unwrap_or_else(|_| PathBuf::from("tutelage"))
}

/// Asks the process `pid` to stop (SIGTERM): a service commits what it has received first.
pub fn terminate(pid: u32) {
    // SAFETY: kill(2) takes two integers and touches no memory of ours; signalling a process
    // that has already exited is harmless (ESRCH).
    unsafe {
        libc::kill(pid as i32, libc::SIGTERM);
    }
}

/// A fresh, empty directory under the system's temporary directory, named for its user and
/// this process (what a benchmark or a test writes its databases and files into).
pub fn scratch_dir(name: &str) -> std::io::Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("tutelage-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

/// Whether something accepts TCP connections at a `tcp/host:port` endpoint.
pub fn is_listening(endpoint: &str) -> bool {
    let Some(addr) = endpoint
        .strip_prefix("tcp/")
        .and_then(|a| a.parse::<std::net::SocketAddr>().ok())
    else {
        return false;
    };
    std::net::TcpStream::connect_timeout(&addr, Duration::from_millis(300)).is_ok()
}

pub async fn wait_listening(endpoint: &str, limit: Duration) {
    let t0 = Instant::now();
    while !is_listening(endpoint) && t0.elapsed() < limit {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
