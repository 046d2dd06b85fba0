//! `hyperpose serve`.

use std::io::Write as _;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Result};
use hyperpose_serve::ServeOptions;

/// Serve a trained run over HTTP (docs/serving.md): predictions, densities and a browser page.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Run folder written by `hyperpose train`.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The model's server flags.
    #[command(flatten)]
    pub server: ServerFlags,
    /// Address to listen on; port 0 picks a free one (the line `listening on http://ADDR`
    /// says which). Loopback by default: put a reverse proxy in front for other machines.
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
    /// Require `Authorization: Bearer TOKEN` on every endpoint but `/` and `/healthz`.
    #[arg(long, value_name = "TOKEN")]
    pub token: Option<String>,
}

/// Batching and limits, shared with `hyperpose bench serve`.
#[derive(clap::Args, Debug)]
pub struct ServerFlags {
    /// Device for the model: cpu or cuda (a `cuda` build).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// At most this many requests share one backbone forward.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// How long the first request of a batch waits for others, in milliseconds.
    #[arg(long, default_value_t = 5)]
    pub batch_wait_ms: u64,
    /// Requests that may wait for the model; beyond that the answer is 429 Too Many Requests.
    #[arg(long, default_value_t = 64)]
    pub queue: usize,
    /// Largest request body in bytes; beyond that the answer is 413.
    #[arg(long, default_value_t = 16 << 20)]
    pub max_body_bytes: usize,
    /// Largest image in pixels (width × height from its header, checked before decoding);
    /// beyond that the answer is 413.
    #[arg(long, default_value_t = 40_000_000)]
    pub max_pixels: u64,
    /// Seconds a request may take; beyond that the answer is 503.
    #[arg(long, default_value_t = 30.0)]
    pub timeout_s: f64,
    /// Highest grid level a request may ask for (0 to 6; level 6 costs seconds and 700 MB per image).
    #[arg(long, default_value_t = hyperpose_serve::DEFAULT_LEVEL)]
    pub max_level: u32,
}

impl ServerFlags {
    /// The library's options for `checkpoint`.
    pub fn options(&self, checkpoint: PathBuf) -> Result<ServeOptions> {
        if !(self.timeout_s.is_finite() && self.timeout_s > 0.0) {
            bail!("--timeout-s must be a positive number of seconds, got {}", self.timeout_s);
        }
        Ok(ServeOptions {
            device: self.device.clone(),
            batch: self.batch,
            batch_wait: Duration::from_millis(self.batch_wait_ms),
            queue: self.queue,
            max_body_bytes: self.max_body_bytes,
            max_pixels: self.max_pixels,
            timeout: Duration::from_secs_f64(self.timeout_s),
            max_level: self.max_level,
            ..ServeOptions::new(checkpoint)
        })
    }
}

/// Serves until SIGTERM or Ctrl-C; prints `listening on http://ADDR` once it accepts.
pub fn run(a: Args) -> Result<()> {
    let opts = ServeOptions { addr: a.addr, token: a.token, ..a.server.options(a.checkpoint)? };
    hyperpose_serve::run(&opts, |addr| {
        println!("listening on http://{addr}");
        let _ = std::io::stdout().flush();
    })
}
