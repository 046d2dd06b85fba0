//! An HTTP service that loads a trained run once and answers with `hyperpose predict`'s numbers.
//!
//! `hyperpose serve` runs [`run`]; [`Service`] is the same server without a socket or
//! signals, for embedding and tests. One worker thread owns the model and batches the requests
//! that arrive together (docs/serving.md has the endpoints, limits and status codes).
//!
//! ```
//! use hyperpose_train::Trainer;
//! use hyperpose_model::{HeadConfig, ModelConfig, TrainConfig};
//! use hyperpose_serve::{ServeOptions, Service};
//! use tower::ServiceExt;
//!
//! // A run folder (here an untrained model; normally `hyperpose train`'s --out).
//! let dir = tempfile::tempdir()?;
//! let cfg = TrainConfig {
//!     image_size: 32,
//!     model: ModelConfig { head: HeadConfig::Hyper { hidden: 8 }, ..ModelConfig::default() },
//!     ..TrainConfig::default()
//! };
//! Trainer::new(cfg)?.checkpoint(dir.path())?;
//!
//! let opts = ServeOptions::new(dir.path());
//! assert_eq!(opts.addr.to_string(), "127.0.0.1:8080"); // loopback unless told otherwise
//! assert_eq!((opts.batch, opts.queue, opts.max_body_bytes), (8, 64, 16 << 20));
//! let service = Service::load(&opts)?;
//! let rt = tokio::runtime::Builder::new_current_thread().build()?;
//! let response = rt.block_on(service.router().oneshot(
//!     axum::http::Request::get("/healthz").body(axum::body::Body::empty())?,
//! ))?;
//! assert_eq!(response.status(), 200);
//! let body = rt.block_on(axum::body::to_bytes(response.into_body(), 1 << 10))?;
//! assert_eq!(&body[..], br#"{"status":"ok"}"#);
//! service.stop();
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod app;
pub mod bench;
pub mod error;
pub mod input;
pub mod worker;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use hyperpose_model::predict::Predictor;

pub use error::ApiError;

/// The grid level of a request that names none: `hyperpose predict`'s `--grid-level` default.
pub const DEFAULT_LEVEL: u32 = 5;

/// `hyperpose serve`'s options ([`ServeOptions::new`] gives its defaults).
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Run folder written by `hyperpose train`.
    pub checkpoint: PathBuf,
    /// Address to listen on (port 0: any free port).
    pub addr: SocketAddr,
    /// `cpu` or `cuda`.
    pub device: String,
    /// At most this many requests share one backbone forward.
    pub batch: usize,
    /// How long the first request of a batch waits for others.
    pub batch_wait: Duration,
    /// Requests that may wait for the model; beyond, 429.
    pub queue: usize,
    /// Largest request body in bytes; beyond, 413.
    pub max_body_bytes: usize,
    /// Largest image in pixels (width × height, read from its header before decoding); beyond, 413.
    pub max_pixels: u64,
    /// A request not answered within this is a 503.
    pub timeout: Duration,
    /// Highest grid level a request may ask for (6 takes seconds and 700 MB per image).
    pub max_level: u32,
    /// When set, requests need `Authorization: Bearer TOKEN` (but `/` and `/healthz`).
    pub token: Option<String>,
    /// Threads of the HTTP runtime; the model's arithmetic runs on its own pool.
    pub http_threads: usize,
}

impl ServeOptions {
    /// The defaults for the run folder `checkpoint`: 127.0.0.1:8080, batches of 8 within 5 ms,
    /// a queue of 64, 16 MiB bodies, 40 megapixel images, 30 s, levels up to 5, no token.
    pub fn new(checkpoint: impl Into<PathBuf>) -> ServeOptions {
        ServeOptions {
            checkpoint: checkpoint.into(),
            addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            device: "cpu".into(),
            batch: 8,
            batch_wait: Duration::from_millis(5),
            queue: 64,
            max_body_bytes: 16 << 20,
            max_pixels: 40_000_000,
            timeout: Duration::from_secs(30),
            max_level: DEFAULT_LEVEL,
            token: None,
            http_threads: 2,
        }
    }

    /// Refuses values that cannot work, naming the flag.
    pub fn check(&self) -> Result<()> {
        if self.batch == 0 {
            bail!("--batch must be at least 1");
        }
        if self.queue == 0 {
            bail!("--queue must be at least 1");
        }
        if self.max_body_bytes == 0 || self.max_pixels == 0 {
            bail!("--max-body-bytes and --max-pixels must be positive");
        }
        if self.timeout.is_zero() {
            bail!("--timeout-s must be positive");
        }
        if self.max_level > so3_grid::MAX_LEVEL {
            bail!("--max-level {} is out of range: 0 to {}", self.max_level, so3_grid::MAX_LEVEL);
        }
        if self.http_threads == 0 {
            bail!("the HTTP runtime needs at least one thread");
        }
        if self.token.as_deref().is_some_and(|t| t.trim().is_empty() || t.trim() != t) {
            bail!("--token must be non-empty, without surrounding spaces");
        }
        Ok(())
    }
}

/// A loaded model behind its worker thread, and the router that talks to it.
pub struct Service {
    state: Arc<app::AppState>,
    worker: std::thread::JoinHandle<()>,
}

impl Service {
    /// Loads `opts.checkpoint` onto `opts.device` and starts the worker.
    pub fn load(opts: &ServeOptions) -> Result<Service> {
        opts.check()?;
        let predictor = hyperpose_workflows::common::load_predictor(&opts.checkpoint, &opts.device)?;
        Service::start(predictor, opts)
    }

    /// Starts the worker on a predictor already in memory.
    pub fn start(predictor: Predictor, opts: &ServeOptions) -> Result<Service> {
        opts.check()?;
        let model_info = serde_json::json!({
            "hyperpose_version": env!("CARGO_PKG_VERSION"),
            "checkpoint": opts.checkpoint.display().to_string(),
            "image_size": predictor.image_size(),
            "default_grid_level": DEFAULT_LEVEL,
            "max_grid_level": opts.max_level,
            "batch": opts.batch,
            "config": predictor.config(),
        });
        let example_png = example_png(&predictor)?;
        let batch = worker::BatchOptions { batch: opts.batch, wait: opts.batch_wait, queue: opts.queue };
        let (queue, worker) = worker::start(predictor, batch).context("cannot start the model's thread")?;
        let state = Arc::new(app::AppState {
            queue,
            max_pixels: opts.max_pixels,
            max_body_bytes: opts.max_body_bytes,
            max_level: opts.max_level,
            timeout: opts.timeout,
            token: opts.token.clone(),
            model_info,
            example_png,
        });
        Ok(Service { state, worker })
    }

    /// The HTTP routes (cheap; every router shares the one worker).
    pub fn router(&self) -> axum::Router {
        app::router(Arc::clone(&self.state))
    }

    /// Lets the worker finish what is queued, then joins it.
    pub fn stop(self) {
        self.state.queue.stop();
        let _ = self.worker.join();
    }
}

/// A SYMSOL render at the model's input size (the first SYMSOL shape the run trained on, else
/// the cube) as PNG, for `/v1/example.png`.
fn example_png(predictor: &Predictor) -> Result<Vec<u8>> {
    let shape = predictor
        .config()
        .shapes
        .iter()
        .find_map(|s| hyperpose_data::Shape::from_name(s))
        .unwrap_or(hyperpose_data::Shape::Cube);
    let size = predictor.image_size() as u32;
    let example = hyperpose_data::render::synthetic_example(shape, 0, 0, size);
    let mut png = Vec::new();
    example
        .image
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .context("cannot encode the example image")?;
    Ok(png)
}

/// Serves `opts` until SIGTERM or Ctrl-C, calling `on_listening` with the bound address once
/// the socket accepts. On the signal it stops accepting, finishes the requests in flight and
/// returns `Ok`.
pub fn run(opts: &ServeOptions, on_listening: impl FnOnce(SocketAddr)) -> Result<()> {
    let service = Service::load(opts)?;
    let runtime = runtime(opts.http_threads)?;
    let served = runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(opts.addr)
            .await
            .with_context(|| format!("cannot listen on {} (--addr)", opts.addr))?;
        on_listening(listener.local_addr()?);
        axum::serve(listener, service.router()).with_graceful_shutdown(shutdown_signal()).await?;
        anyhow::Ok(())
    });
    service.stop();
    served
}

/// The small multi-threaded runtime of the HTTP side: `threads` workers and as many threads
/// for image decoding.
pub fn runtime(threads: usize) -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(threads)
        .max_blocking_threads(threads)
        .thread_name("hyperpose-http")
        .enable_all()
        .build()
        .context("cannot start the HTTP runtime")
}

/// Resolves on SIGTERM or Ctrl-C.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
    eprintln!("stopping: no new connections, finishing the requests in flight");
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_default_level_is_predicts() {
        let r = hyperpose_workflows::predict::PredictRequest::new("run", vec![]);
        assert_eq!(super::DEFAULT_LEVEL, r.grid_level);
    }
}
