//! `hyperpose serve` over real HTTP: every endpoint, every refusal and its status, answers
//! equal to `hyperpose predict --json` under concurrent load, a clean stop on SIGTERM with a
//! request in flight, and the browser page in headless Chromium when it is installed.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use serde_json::Value;

fn hyperpose() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hyperpose"));
    c.stdout(Stdio::piped()).stderr(Stdio::piped());
    c
}

/// One tiny trained run for every test of this file (training takes a few seconds).
fn run_dir() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        // Kept for the whole test binary, in cargo's scratch folder for integration tests.
        let dir = tempfile::tempdir_in(env!("CARGO_TARGET_TMPDIR")).unwrap().keep();
        let cfg = dir.join("tiny.toml");
        std::fs::write(
            &cfg,
            "iterations = 2\nbatch_size = 2\nimage_size = 32\nqueries = 8\nwarmup = 1\ncheckpoint_every = 0\n\
             shapes = [\"cube\"]\n[model.head]\nkind = \"hyper\"\nhidden = 8\n",
        )
        .unwrap();
        let o = hyperpose().args(["train", "--quiet", "--config"]).arg(&cfg).arg("--out").arg(dir.join("run")).output();
        let o = o.unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        dir.join("run")
    })
}

/// A test image file: a SYMSOL cube under a rotation chosen by `k`, on a larger canvas.
fn image_file(dir: &Path, k: u32) -> PathBuf {
    let r = so3_grid::euler_to_rotation(
        so3_grid::EulerOrder::ZYX,
        so3_grid::EulerConvention::Intrinsic,
        [0.3 * f64::from(k), -0.2 + 0.1 * f64::from(k), 1.1],
    );
    let mut photo = image::RgbImage::from_pixel(70 + k, 60, image::Rgb([250, 250, 250]));
    image::imageops::overlay(&mut photo, &hyperpose_data::render::render(hyperpose_data::Shape::Cube, &r, 40), 15, 10);
    let path = dir.join(format!("img{k}.png"));
    photo.save(&path).unwrap();
    path
}

/// A running `hyperpose serve` on 127.0.0.1:0, killed on drop; its stderr is collected.
struct Server {
    child: Child,
    base: String,
    log: Arc<Mutex<String>>,
}

impl Server {
    fn start(extra: &[&str]) -> Server {
        let mut c = hyperpose();
        c.args(["serve", "--addr", "127.0.0.1:0", "--checkpoint"]).arg(run_dir()).args(extra);
        let mut child = c.spawn().unwrap();
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let log = Arc::new(Mutex::new(String::new()));
        let mut err = child.stderr.take().unwrap();
        let sink = Arc::clone(&log);
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n) = err.read(&mut buf) {
                if n == 0 {
                    break;
                }
                sink.lock().unwrap().push_str(&String::from_utf8_lossy(&buf[..n]));
            }
        });
        let mut line = String::new();
        out.read_line(&mut line).unwrap();
        let addr = line
            .trim()
            .strip_prefix("listening on http://")
            .unwrap_or_else(|| panic!("first line '{line}', stderr: {}", log.lock().unwrap()))
            .to_string();
        assert!(addr.starts_with("127.0.0.1:") && !addr.ends_with(":0"), "{addr}");
        Server { child, base: format!("http://{addr}"), log }
    }

    fn addr(&self) -> &str {
        self.base.strip_prefix("http://").unwrap()
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into()
}

/// An answer: status, Content-Type and body.
struct Answer {
    status: u16,
    content_type: String,
    headers: Vec<(String, String)>,
    body: Vec<u8>,
}

impl Answer {
    fn json(&self) -> Value {
        assert!(self.content_type.starts_with("application/json"), "{} {}", self.status, self.content_type);
        serde_json::from_slice(&self.body).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&self.body)))
    }

    /// The `error` message of a JSON error with `status`.
    fn error(&self, status: u16) -> String {
        assert_eq!(self.status, status, "{}", String::from_utf8_lossy(&self.body));
        self.json()["error"].as_str().unwrap().to_string()
    }

    fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(k, _)| k.eq_ignore_ascii_case(name)).map(|(_, v)| v.as_str())
    }
}

fn answer(mut r: ureq::http::Response<ureq::Body>) -> Answer {
    let status = r.status().as_u16();
    let headers: Vec<(String, String)> =
        r.headers().iter().map(|(k, v)| (k.to_string(), v.to_str().unwrap_or("").to_string())).collect();
    let content_type = r.headers().get("content-type").map(|v| v.to_str().unwrap().to_string()).unwrap_or_default();
    let body = r.body_mut().with_config().limit(1 << 30).read_to_vec().unwrap();
    Answer { status, content_type, headers, body }
}

fn get(agent: &ureq::Agent, url: &str, headers: &[(&str, &str)]) -> Answer {
    let mut req = agent.get(url);
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    answer(req.call().unwrap())
}

fn post(agent: &ureq::Agent, url: &str, content_type: &str, body: &[u8], headers: &[(&str, &str)]) -> Answer {
    let mut req = agent.post(url).header("Content-Type", content_type);
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    answer(req.send(body).unwrap())
}

/// `hyperpose predict --json` on `file` with `flags`.
fn cli_predict(file: &Path, flags: &[&str]) -> Value {
    let o = hyperpose().args(["predict", "--json", "--checkpoint"]).arg(run_dir()).args(flags).arg(file).output();
    let o = o.unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// The same report; `exact`: the same numbers bit for bit, else float32 rounding of batched
/// features allowed (the same grid rotations, log densities within 1e-5).
fn assert_same_prediction(served: &Value, cli: &Value, exact: bool) {
    let strip = |v: &Value| {
        let mut v = v.clone();
        let o = v.as_object_mut().unwrap();
        o.remove("image");
        o.remove("plot_svg");
        v
    };
    let (a, b) = (strip(served), strip(cli));
    if exact {
        assert_eq!(a, b);
        return;
    }
    let close = |x: &Value, y: &Value| {
        let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
        assert!((x - y).abs() < 1e-5, "{x} vs {y}:\n{a}\n{b}");
    };
    close(&a["entropy"], &b["entropy"]);
    assert_eq!(a["num_modes"], b["num_modes"]);
    assert_eq!(a["grid_level"], b["grid_level"]);
    let modes = |v: &Value| -> Vec<Value> {
        std::iter::once(v["mode"].clone()).chain(v["top_modes"].as_array().unwrap().iter().cloned()).collect()
    };
    let (ma, mb) = (modes(&a), modes(&b));
    assert_eq!(ma.len(), mb.len());
    for (x, y) in ma.iter().zip(&mb) {
        assert_eq!(x["rotation"], y["rotation"], "{a}\n{b}");
        assert_eq!(x["quaternion_wxyz"], y["quaternion_wxyz"]);
        close(&x["log_density"], &y["log_density"]);
    }
}

fn multipart(fields: &[(&str, Option<&str>, &[u8])]) -> (String, Vec<u8>) {
    let boundary = "hyperposeBOUNDARY7f3a";
    let mut body = Vec::new();
    for (name, file, data) in fields {
        write!(body, "--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"").unwrap();
        match file {
            Some(f) => write!(body, "; filename=\"{f}\"\r\nContent-Type: image/png\r\n\r\n").unwrap(),
            None => write!(body, "\r\n\r\n").unwrap(),
        }
        body.extend_from_slice(data);
        body.extend_from_slice(b"\r\n");
    }
    write!(body, "--{boundary}--\r\n").unwrap();
    (format!("multipart/form-data; boundary={boundary}"), body)
}

fn read_npy(bytes: &[u8]) -> Vec<f32> {
    npyz::NpyFile::new(bytes).unwrap().into_vec().unwrap()
}

#[test]
fn every_endpoint_answers_with_predicts_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let img = image_file(dir.path(), 1);
    let png = std::fs::read(&img).unwrap();
    let server = Server::start(&[]);
    let a = agent();

    assert_eq!(get(&a, &server.url("/healthz"), &[]).json(), serde_json::json!({"status": "ok"}));
    let model = get(&a, &server.url("/v1/model"), &[]).json();
    assert_eq!(model["image_size"], 32);
    assert_eq!(model["default_grid_level"], 5);
    assert_eq!(model["config"]["image_size"], 32);
    assert_eq!(model["hyperpose_version"], env!("CARGO_PKG_VERSION"));
    let page = get(&a, &server.url("/"), &[]);
    assert!(page.content_type.starts_with("text/html"));
    let page = String::from_utf8(page.body).unwrap();
    assert!(page.contains("/v1/predict") && page.contains("/v1/example.png") && !page.contains("http://"));
    let example = get(&a, &server.url("/v1/example.png"), &[]);
    assert_eq!(example.content_type, "image/png");
    assert_eq!(image::load_from_memory(&example.body).unwrap().width(), 32);

    // One request at a time: a batch of one, the same computation as the command's.
    let served = post(&a, &server.url("/v1/predict?level=2&top_k=3"), "image/png", &png, &[]);
    assert_eq!(served.status, 200, "{}", String::from_utf8_lossy(&served.body));
    let served = served.json();
    assert_eq!(served["image"], "upload");
    assert_eq!(served["top_modes"].as_array().unwrap().len(), 3);
    assert_same_prediction(&served, &cli_predict(&img, &["--grid-level", "2", "--top-k", "3"]), true);
    // The default level is predict's (5); octet-stream is taken too.
    let served = post(&a, &server.url("/v1/predict"), "application/octet-stream", &png, &[]).json();
    assert_eq!(served["grid_level"], 5);
    assert_same_prediction(&served, &cli_predict(&img, &[]), true);
    // A box, as `predict --bbox`.
    let served = post(&a, &server.url("/v1/predict?level=2&bbox=10,5,60,55"), "image/png", &png, &[]).json();
    assert_same_prediction(&served, &cli_predict(&img, &["--grid-level", "2", "--bbox", "10,5,60,55"]), true);
    // The plot.
    let served = post(&a, &server.url("/v1/predict?level=2&plot=svg"), "image/png", &png, &[]).json();
    let svg = served["plot_svg"].as_str().unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("class=\"point\""), "{}", &svg[..200.min(svg.len())]);
    // Samples: `predict --samples N --seed S`'s rotations.
    let sampled = post(&a, &server.url("/v1/predict?level=2&samples=7&seed=3"), "image/png", &png, &[]).json();
    assert_eq!(sampled["samples_wxyz"].as_array().unwrap().len(), 7);
    let cli = cli_predict(&img, &["--grid-level", "2", "--samples", "7", "--seed", "3"]);
    assert_same_prediction(&sampled, &cli, true);
    let other = post(&a, &server.url("/v1/predict?level=2&samples=7&seed=4"), "image/png", &png, &[]).json();
    assert_ne!(other["samples_wxyz"], sampled["samples_wxyz"]);
    // Coarse to fine: `predict --fast-level`'s modes, entropy and samples.
    let fast = post(&a, &server.url("/v1/predict?fast_level=6&samples=5&seed=2"), "image/png", &png, &[]).json();
    assert_eq!(fast["grid_level"], 6);
    let cli = cli_predict(&img, &["--fast-level", "6", "--samples", "5", "--seed", "2"]);
    assert_same_prediction(&fast, &cli, true);
    let refused = post(&a, &server.url("/v1/predict?fast_level=9"), "image/png", &png, &[]);
    assert_eq!(refused.status, 400);
    assert!(refused.json()["error"].as_str().unwrap().contains("from 3 to 7"));

    // The density as .npy, equal to `predict --density-out`.
    let npy = post(&a, &server.url("/v1/density?level=2"), "image/png", &png, &[]);
    assert_eq!(npy.status, 200);
    assert_eq!(npy.content_type, "application/octet-stream");
    let served_density = read_npy(&npy.body);
    let out = dir.path().join("d.npy");
    let o = hyperpose()
        .args(["predict", "--grid-level", "2", "--density-out"])
        .arg(&out)
        .arg("--checkpoint")
        .arg(run_dir())
        .arg(&img)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(served_density, read_npy(&std::fs::read(&out).unwrap()));
    assert_eq!(served_density.len(), 4608);

    // Log densities at rotations: at grid points, the grid's own values; matrices (nested or
    // flat) and quaternions.
    let grid = so3_grid::HopfGrid::new(2).unwrap();
    let (r0, r1) = (grid.rotation(11), grid.rotation(4000));
    let m = so3_grid::to_row_major(&r0);
    let q = nalgebra::UnitQuaternion::from_rotation_matrix(&r1);
    let rotations =
        serde_json::json!([[[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]], m, [q.w, q.i, q.j, q.k],]);
    let rotations = rotations.to_string();
    let (ct, body) = multipart(&[("image", Some("img.png"), &png), ("rotations", None, rotations.as_bytes())]);
    let ld = post(&a, &server.url("/v1/log_density?level=2"), &ct, &body, &[]).json();
    let values: Vec<f64> = ld["log_density"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(values.len(), 3);
    for (v, i) in values.iter().zip([11, 11, 4000]) {
        assert!((v - f64::from(served_density[i])).abs() < 1e-4, "{v} vs {}", served_density[i]);
    }

    // One log line per request: method, path, status, milliseconds.
    let log = server.log();
    let line = log.lines().find(|l| l.starts_with("POST /v1/density ")).unwrap_or_else(|| panic!("{log}"));
    let parts: Vec<&str> = line.split_whitespace().collect();
    assert_eq!(&parts[..3], ["POST", "/v1/density", "200"], "{line}");
    assert!(parts[3].parse::<f64>().is_ok() && parts[4] == "ms", "{line}");
}

/// A PNG chunk with its CRC-32.
fn chunk(kind: &[u8; 4], data: &[u8]) -> Vec<u8> {
    let mut crc = 0xffff_ffffu32;
    for &b in kind.iter().chain(data) {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 { (crc >> 1) ^ 0xedb8_8320 } else { crc >> 1 };
        }
    }
    let mut out = (data.len() as u32).to_be_bytes().to_vec();
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    out.extend_from_slice(&(!crc).to_be_bytes());
    out
}

/// A valid PNG header claiming `w`×`h` RGB pixels, followed by a few bytes of image data.
fn huge_png_header(w: u32, h: u32) -> Vec<u8> {
    let mut ihdr = w.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    png.extend(chunk(b"IHDR", &ihdr));
    png.extend(chunk(b"IDAT", &[0x78, 0x9c, 0x03, 0x00]));
    png.extend(chunk(b"IEND", &[]));
    png
}

/// Sends a request head declaring `length` body bytes but no body, and reads the answer.
fn declared_length_only(addr: &str, path: &str, length: usize) -> (u16, Value) {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(
        s,
        "POST {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: image/png\r\nContent-Length: {length}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let mut answer = Vec::new();
    let _ = s.read_to_end(&mut answer);
    let text = String::from_utf8_lossy(&answer).to_string();
    let status: u16 = text.split_whitespace().nth(1).unwrap().parse().unwrap();
    let body = text.split("\r\n\r\n").nth(1).unwrap_or("");
    (status, serde_json::from_str(body).unwrap_or_else(|e| panic!("{e}: {text}")))
}

#[test]
fn bad_requests_are_json_errors_that_say_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let png = std::fs::read(image_file(dir.path(), 2)).unwrap();
    let server = Server::start(&["--max-body-bytes", "100000", "--max-level", "4"]);
    let a = agent();
    let predict = server.url("/v1/predict?level=1");

    // 413: a body over --max-body-bytes (refused from its declared length, before reading it).
    let (status, body) = declared_length_only(server.addr(), "/v1/predict?level=1", 2_000_000);
    assert_eq!(status, 413, "{body}");
    assert!(body["error"].as_str().unwrap().contains("--max-body-bytes"), "{body}");
    // 413: a header claiming 30000×30000 pixels, refused before decoding.
    let msg = post(&a, &predict, "image/png", &huge_png_header(30000, 30000), &[]).error(413);
    assert!(msg.contains("30000×30000") && msg.contains("--max-pixels"), "{msg}");
    // 415: not an image, by Content-Type or by content.
    let msg = post(&a, &predict, "text/plain", b"hello", &[]).error(415);
    assert!(msg.contains("text/plain"), "{msg}");
    let msg = post(&a, &predict, "application/octet-stream", b"this is not an image at all", &[]).error(415);
    assert!(msg.contains("not a PNG or JPEG"), "{msg}");
    // 400: a truncated image.
    let msg = post(&a, &predict, "image/png", &png[..png.len() / 2], &[]).error(400);
    assert!(msg.contains("truncated or corrupt"), "{msg}");
    let msg = post(&a, &predict, "image/png", b"", &[]).error(400);
    assert!(msg.contains("empty"), "{msg}");
    // 400: bad options, each named.
    let msg = post(&a, &server.url("/v1/predict?level=5"), "image/png", &png, &[]).error(400);
    assert!(msg.contains("level=5") && msg.contains("--max-level"), "{msg}");
    let msg = post(&a, &server.url("/v1/predict?level=1&bbox=1,2,3"), "image/png", &png, &[]).error(400);
    assert!(msg.contains("bbox"), "{msg}");
    let msg = post(&a, &server.url("/v1/predict?level=1&bbox=0,0,500,500"), "image/png", &png, &[]).error(400);
    assert!(msg.contains("bbox"), "{msg}");
    let msg = post(&a, &server.url("/v1/predict?top_k=many"), "image/png", &png, &[]).error(400);
    assert!(msg.contains("top_k"), "{msg}");
    let msg = post(&a, &server.url("/v1/predict?colour=red"), "image/png", &png, &[]).error(400);
    assert!(msg.contains("colour"), "{msg}");
    let msg = post(&a, &server.url("/v1/predict?plot=png"), "image/png", &png, &[]).error(400);
    assert!(msg.contains("svg"), "{msg}");
    // Not a rotation: 400 naming the index.
    let rotations = b"[[1,0,0,0], [[1,0,0],[0,1,0],[0,0,3]]]";
    let (ct, body) = multipart(&[("image", Some("a.png"), &png), ("rotations", None, rotations)]);
    let msg = post(&a, &server.url("/v1/log_density?level=1"), &ct, &body, &[]).error(400);
    assert!(msg.contains("rotation 1") && msg.contains("not a rotation"), "{msg}");
    let (ct, body) = multipart(&[("image", Some("a.png"), &png)]);
    let msg = post(&a, &server.url("/v1/log_density?level=1"), &ct, &body, &[]).error(400);
    assert!(msg.contains("rotations"), "{msg}");
    let msg = post(&a, &server.url("/v1/log_density"), "image/png", &png, &[]).error(400);
    assert!(msg.contains("multipart"), "{msg}");
    // Unknown paths and methods.
    let msg = get(&a, &server.url("/v2/nothing"), &[]).error(404);
    assert!(msg.contains("/v2/nothing"), "{msg}");
    let msg = get(&a, &server.url("/v1/predict"), &[]).error(405);
    assert!(msg.contains("POST"), "{msg}");
    // Still serving after all of that.
    assert_eq!(post(&a, &predict, "image/png", &png, &[]).status, 200);
    assert!(!server.log().contains("panicked"), "{}", server.log());
}

#[test]
fn a_token_guards_everything_but_the_page_and_health() {
    let dir = tempfile::tempdir().unwrap();
    let png = std::fs::read(image_file(dir.path(), 3)).unwrap();
    let server = Server::start(&["--token", "s3cret"]);
    let a = agent();
    let predict = server.url("/v1/predict?level=1");
    let msg = post(&a, &predict, "image/png", &png, &[]).error(401);
    assert!(msg.contains("Bearer"), "{msg}");
    let wrong = post(&a, &predict, "image/png", &png, &[("Authorization", "Bearer nope")]);
    assert!(wrong.error(401).contains("wrong token"));
    assert_eq!(wrong.header("www-authenticate"), Some("Bearer"));
    assert_eq!(get(&a, &server.url("/v1/model"), &[]).status, 401);
    assert_eq!(post(&a, &predict, "image/png", &png, &[("Authorization", "Bearer s3cret")]).status, 200);
    assert_eq!(get(&a, &server.url("/healthz"), &[]).status, 200);
    assert_eq!(get(&a, &server.url("/"), &[]).status, 200);
}

#[test]
fn a_full_queue_is_429_and_a_slow_answer_503() {
    let dir = tempfile::tempdir().unwrap();
    let png = Arc::new(std::fs::read(image_file(dir.path(), 4)).unwrap());
    // One request computing, one waiting: of 12 at once, some find the queue full.
    let server = Server::start(&["--queue", "1", "--batch", "1"]);
    let url = server.url("/v1/predict?level=5");
    let answers: Vec<Answer> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..12)
            .map(|_| {
                let (png, url) = (Arc::clone(&png), url.clone());
                s.spawn(move || post(&agent(), &url, "image/png", &png, &[]))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let full: Vec<&Answer> = answers.iter().filter(|a| a.status == 429).collect();
    assert!(!full.is_empty(), "{:?}", answers.iter().map(|a| a.status).collect::<Vec<_>>());
    assert!(full[0].error(429).contains("--queue"));
    assert_eq!(full[0].header("retry-after"), Some("1"));
    assert!(answers.iter().all(|a| a.status == 200 || a.status == 429));
    assert!(answers.iter().any(|a| a.status == 200));
    drop(server);

    let server = Server::start(&["--timeout-s", "0.001"]);
    let msg = post(&agent(), &server.url("/v1/predict?level=5"), "image/png", &png, &[]).error(503);
    assert!(msg.contains("--timeout-s"), "{msg}");
    // The worker skips the abandoned job and goes on.
    assert_eq!(get(&agent(), &server.url("/healthz"), &[]).status, 200);
}

#[test]
fn concurrent_requests_are_batched_and_equal_predicts_answers() {
    let dir = tempfile::tempdir().unwrap();
    let files: Vec<PathBuf> = (0..4).map(|k| image_file(dir.path(), 10 + k)).collect();
    let pngs: Vec<Vec<u8>> = files.iter().map(|f| std::fs::read(f).unwrap()).collect();
    let expected: Vec<Value> = files.iter().map(|f| cli_predict(f, &["--grid-level", "3"])).collect();
    let server = Server::start(&["--batch-wait-ms", "20"]);
    let url = server.url("/v1/predict?level=3");
    let start = Instant::now();
    let answers: Vec<(usize, Answer)> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..8)
            .map(|t| {
                let (pngs, url) = (&pngs, &url);
                s.spawn(move || {
                    let a = agent();
                    (0..25)
                        .map(|i| {
                            let k = (t + i) % pngs.len();
                            (k, post(&a, url, "image/png", &pngs[k], &[]))
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(answers.len(), 200);
    for (k, a) in &answers {
        assert_eq!(a.status, 200, "{}", String::from_utf8_lossy(&a.body));
        assert_same_prediction(&a.json(), &expected[*k], false);
    }
    eprintln!("200 requests from 8 clients in {:.1} s", start.elapsed().as_secs_f64());
}

#[test]
fn sigterm_finishes_the_request_in_flight_and_exits_0() {
    let dir = tempfile::tempdir().unwrap();
    let png = std::fs::read(image_file(dir.path(), 5)).unwrap();
    // The worker holds the request for a second waiting for a batch: in flight at SIGTERM.
    let mut server = Server::start(&["--batch-wait-ms", "1500"]);
    let url = server.url("/v1/predict?level=2");
    let in_flight = std::thread::spawn(move || post(&agent(), &url, "image/png", &png, &[]));
    std::thread::sleep(Duration::from_millis(500));
    assert!(server.log().is_empty(), "the request is still waiting: {}", server.log());
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(server.child.id() as i32, libc::SIGTERM) }, 0);
    let answer = in_flight.join().unwrap();
    assert_eq!(answer.status, 200, "{}", String::from_utf8_lossy(&answer.body));
    assert!(answer.json()["top_modes"].is_array());
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(s) = server.child.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < deadline, "still running after SIGTERM: {}", server.log());
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "{status:?}: {}", server.log());
    // It stopped listening.
    assert!(std::net::TcpStream::connect(server.addr()).is_err());
}

/// Headless Chromium on `/?example=1`: the page fetches the example image, uploads it and
/// shows the plot and the modes table.
#[test]
fn the_page_uploads_the_example_in_a_headless_browser() {
    let Some(browser) = ["chromium", "chromium-browser"].into_iter().find(|b| {
        Command::new(b).arg("--version").stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok_and(|s| s.success())
    }) else {
        eprintln!("SKIPPED: no chromium or chromium-browser on PATH (apt-get install chromium)");
        return;
    };
    let server = Server::start(&[]);
    let url = server.url("/?example=1");
    let profile = tempfile::tempdir().unwrap();
    let common = |c: &mut Command| {
        c.args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--virtual-time-budget=20000",
            "--window-size=1200,900",
        ]);
        c.arg(format!("--user-data-dir={}", profile.path().display()));
    };
    let mut dom = Command::new(browser);
    common(&mut dom);
    let o = dom.arg("--dump-dom").arg(&url).output().unwrap();
    let html = String::from_utf8_lossy(&o.stdout);
    assert!(html.contains("<svg"), "no plot in the DOM: {}\n{}", &html[..html.len().min(3000)], server.log());
    let table = &html[html.find("id=\"modes\"").expect("the modes table")..];
    assert!(table.find("<td>1</td>").is_some_and(|i| i < table.find("</table>").unwrap()), "no mode rows");
    assert!(html.contains(">done<"), "{}", &html[..html.len().min(3000)]);
    let log = server.log();
    assert!(log.contains("GET /v1/example.png 200") && log.contains("POST /v1/predict 200"), "{log}");

    let shot = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target/serve-page.png");
    let mut screenshot = Command::new(browser);
    common(&mut screenshot);
    let o = screenshot.arg(format!("--screenshot={}", shot.display())).arg(&url).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(image::open(&shot).unwrap().width(), 1200);
}
