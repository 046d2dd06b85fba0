//! `hyperpose bench serve`: the server in this process on 127.0.0.1:0, a fixed number of
//! `/v1/predict` requests from 1, 4, 16… concurrent clients (one JSON line per client count:
//! requests/s, p50 and p99 latency), and the same images through [`Predictor::predict`]
//! directly for comparison.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use hyperpose_model::predict::{PredictOptions, Predictor};
use serde_json::json;
use so3_grid::HopfGrid;

use crate::{ServeOptions, Service};

/// What `hyperpose bench serve` measures.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// The server's options (checkpoint, batching, limits); its address is ignored.
    pub serve: ServeOptions,
    /// Requests per client count (split among the clients).
    pub requests: usize,
    /// The concurrent client counts to measure.
    pub clients: Vec<usize>,
    /// Grid level of every request.
    pub level: u32,
}

/// Latency statistics of one measured round.
fn summary(
    mode: &str,
    clients: usize,
    level: u32,
    wall: Duration,
    mut ms: Vec<f64>,
    errors: usize,
) -> serde_json::Value {
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| -> f64 {
        if ms.is_empty() {
            return f64::NAN;
        }
        let i = ((q * ms.len() as f64).ceil() as usize).clamp(1, ms.len()) - 1;
        ms[i]
    };
    let round = |v: f64| (v * 100.0).round() / 100.0;
    json!({
        "bench": "serve",
        "mode": mode,
        "clients": clients,
        "requests": ms.len() + errors,
        "errors": errors,
        "level": level,
        "requests_per_s": round(ms.len() as f64 / wall.as_secs_f64()),
        "p50_ms": round(at(0.5)),
        "p99_ms": round(at(0.99)),
        "wall_s": round(wall.as_secs_f64()),
    })
}

/// Runs the benchmark, calling `line` with each JSON line: `direct` (the Predictor on one
/// thread, image after image) first, then `http` per client count.
pub fn bench_serve(opts: &BenchOptions, mut line: impl FnMut(&serde_json::Value)) -> Result<()> {
    if opts.requests == 0 || opts.clients.is_empty() || opts.clients.contains(&0) {
        bail!("--requests and every --clients count must be positive");
    }
    let predictor = hyperpose_workflows::common::load_predictor(&opts.serve.checkpoint, &opts.serve.device)?;
    let png = crate::example_png(&predictor)?;
    let image = crate::input::decode_upload(&png, u64::MAX).map_err(anyhow::Error::msg)?;

    let grid = HopfGrid::new(opts.level)?;
    let options = PredictOptions::default();
    predictor.predict(&image, &grid, &options)?; // builds the grid's rows once
    let start = Instant::now();
    let mut ms = Vec::with_capacity(opts.requests);
    for _ in 0..opts.requests {
        let t = Instant::now();
        predictor.predict(&image, &grid, &options)?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    line(&summary("direct", 1, opts.level, start.elapsed(), ms, 0));
    drop(grid);

    run_http(predictor, opts, &png, line)
}

fn run_http(
    predictor: Predictor,
    opts: &BenchOptions,
    png: &[u8],
    mut line: impl FnMut(&serde_json::Value),
) -> Result<()> {
    // Every client may wait at once.
    let max_clients = opts.clients.iter().copied().max().unwrap_or(1);
    let serve = ServeOptions { queue: opts.serve.queue.max(max_clients), ..opts.serve.clone() };
    let service = Service::start(predictor, &serve)?;
    let runtime = crate::runtime(serve.http_threads)?;
    let listener = runtime.block_on(tokio::net::TcpListener::bind(("127.0.0.1", 0)))?;
    let addr = listener.local_addr()?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let router = service.router();
    let server = runtime.spawn(async move {
        axum::serve(listener, router)
            .with_graceful_shutdown(async {
                let _ = stopped.await;
            })
            .await
    });
    let path = format!("/v1/predict?level={}", opts.level);
    let measured = (|| -> Result<()> {
        let (status, body) = post(addr, &path, png)?;
        if status != 200 {
            bail!("the server answered {status}: {}", String::from_utf8_lossy(&body));
        }
        for &clients in &opts.clients {
            let start = Instant::now();
            let results: Vec<Result<Vec<f64>>> = std::thread::scope(|s| {
                let handles: Vec<_> = (0..clients)
                    .map(|c| {
                        let n = opts.requests / clients + usize::from(c < opts.requests % clients);
                        let path = &path;
                        s.spawn(move || -> Result<Vec<f64>> {
                            let mut ms = Vec::with_capacity(n);
                            for _ in 0..n {
                                let t = Instant::now();
                                let (status, body) = post(addr, path, png)?;
                                if status != 200 {
                                    bail!("the server answered {status}: {}", String::from_utf8_lossy(&body));
                                }
                                ms.push(t.elapsed().as_secs_f64() * 1e3);
                            }
                            Ok(ms)
                        })
                    })
                    .collect();
                handles.into_iter().map(|h| h.join().unwrap_or_else(|_| bail!("a client thread panicked"))).collect()
            });
            let wall = start.elapsed();
            let mut ms = Vec::new();
            for r in results {
                ms.extend(r?);
            }
            line(&summary("http", clients, opts.level, wall, ms, 0));
        }
        Ok(())
    })();
    let _ = stop.send(());
    let _ = runtime.block_on(server);
    service.stop();
    measured
}

/// One HTTP/1.1 POST of a PNG body on a fresh connection: the status and the body.
fn post(addr: SocketAddr, path: &str, body: &[u8]) -> Result<(u16, Vec<u8>)> {
    let mut s = TcpStream::connect(addr).with_context(|| format!("cannot connect to {addr}"))?;
    s.set_nodelay(true)?;
    write!(
        s,
        "POST {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: image/png\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    )?;
    s.write_all(body)?;
    let mut answer = Vec::new();
    s.read_to_end(&mut answer)?;
    let head_end = answer.windows(4).position(|w| w == b"\r\n\r\n").context("the answer has no HTTP head")?;
    let head = String::from_utf8_lossy(&answer[..head_end]);
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse::<u16>().ok())
        .with_context(|| format!("no status in '{head}'"))?;
    Ok((status, answer[head_end + 4..].to_vec()))
}
