//! The HTTP side: routes, query parameters, the middleware (request log, JSON errors, token,
//! caught panics) and the hand-off of each image to the model's worker.

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Multipart, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use hyperpose_model::predict::PredictOptions;
use nalgebra::Rotation3;
use serde::Deserialize;
use tokio::sync::oneshot;

use crate::error::{panic_message, ApiError};
use crate::input::{check_image_content_type, decode_upload};
use crate::worker::{Job, Output, PredictTask, Queue, Task};
use crate::DEFAULT_LEVEL;

/// The page at `/`.
const PAGE: &str = include_str!("page.html");

/// Most rotations `/v1/log_density` takes in one request.
pub const MAX_ROTATIONS: usize = 1_000_000;
/// Most samples `/v1/predict` draws in one request.
pub const MAX_SAMPLES: usize = 100_000;
/// The plot's grid level when `plot_level` is not given (a larger grid makes an SVG of
/// hundreds of megabytes).
pub const DEFAULT_PLOT_LEVEL: u32 = 3;

/// What every handler shares.
pub(crate) struct AppState {
    pub queue: Queue,
    pub max_pixels: u64,
    pub max_body_bytes: usize,
    pub max_level: u32,
    pub timeout: Duration,
    pub token: Option<String>,
    pub model_info: serde_json::Value,
    pub example_png: Vec<u8>,
}

/// The router over `state`.
pub(crate) fn router(state: Arc<AppState>) -> Router {
    let routes = Router::new();
    // A handler that panics, to check that the panic layer answers for it.
    #[cfg(test)]
    let routes = routes.route("/test/panic", get(panicking_handler));
    routes
        .route("/", get(index))
        .route("/healthz", get(healthz))
        .route("/v1/model", get(model_info))
        .route("/v1/example.png", get(example_png))
        .route("/v1/predict", post(predict))
        .route("/v1/log_density", post(log_density))
        .route("/v1/density", post(density))
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(state.max_body_bytes))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(|p: Box<dyn std::any::Any + Send>| {
            ApiError::internal(format!("the request handler panicked: {}", panic_message(&*p))).into_response()
        }))
        .layer(middleware::from_fn_with_state(Arc::clone(&state), require_token))
        .layer(middleware::from_fn_with_state(Arc::clone(&state), json_errors))
        .layer(middleware::from_fn(log_request))
        .with_state(state)
}

#[cfg(test)]
async fn panicking_handler() -> &'static str {
    panic!("a test handler panicked")
}

/// One line per request on stderr: method, path, status, milliseconds.
async fn log_request(req: Request, next: Next) -> Response {
    let (method, path) = (req.method().clone(), req.uri().path().to_string());
    let start = Instant::now();
    let response = next.run(req).await;
    eprintln!("{method} {path} {} {:.1} ms", response.status().as_u16(), start.elapsed().as_secs_f64() * 1e3);
    response
}

/// Turns the plain-text error answers of axum's extractors and router (body too large, bad
/// query, no such route, wrong method) into `{"error": ...}` like every other error.
async fn json_errors(State(state): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let (method, path) = (req.method().clone(), req.uri().path().to_string());
    // A body declared too large is refused before a byte of it is read.
    let declared = req.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()?.parse::<u64>().ok());
    if let Some(n) = declared.filter(|&n| n > state.max_body_bytes as u64) {
        return ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!(
                "the request body is {n} bytes, more than the limit of {} (--max-body-bytes)",
                state.max_body_bytes
            ),
        )
        .into_response();
    }
    let response = next.run(req).await;
    let status = response.status();
    let is_json = response
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return response;
    }
    let allow = response.headers().get(header::ALLOW).cloned();
    let text = match axum::body::to_bytes(response.into_body(), 64 * 1024).await {
        Ok(b) => String::from_utf8_lossy(&b).trim().to_string(),
        Err(_) => String::new(),
    };
    let message = match status {
        StatusCode::PAYLOAD_TOO_LARGE => {
            format!("the request body is larger than the limit of {} bytes (--max-body-bytes)", state.max_body_bytes)
        }
        StatusCode::METHOD_NOT_ALLOWED => {
            let allowed =
                if path.starts_with("/v1/") && !path.ends_with(".png") && path != "/v1/model" { "POST" } else { "GET" };
            format!("{method} is not allowed on {path}: use {allowed}")
        }
        _ if text.is_empty() => status.canonical_reason().unwrap_or("error").to_string(),
        _ => text,
    };
    let mut r = ApiError::new(status, message).into_response();
    if let Some(allow) = allow {
        r.headers_mut().insert(header::ALLOW, allow);
    }
    r
}

/// With `--token`, every path but `/` and `/healthz` needs `Authorization: Bearer TOKEN`.
async fn require_token(State(state): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    if let Some(token) = &state.token {
        let open = req.method() == Method::GET && matches!(req.uri().path(), "/" | "/healthz");
        let given = req.headers().get(header::AUTHORIZATION).and_then(|v| v.to_str().ok());
        let ok = given.and_then(|v| v.strip_prefix("Bearer ")).is_some_and(|t| same(t.trim(), token));
        if !open && !ok {
            let what = if given.is_some() { "a wrong token" } else { "no Authorization header" };
            return ApiError::new(
                StatusCode::UNAUTHORIZED,
                format!("this server needs 'Authorization: Bearer TOKEN' (--token); the request has {what}"),
            )
            .into_response();
        }
    }
    next.run(req).await
}

/// String equality whose time does not depend on where the strings first differ.
fn same(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

async fn not_found(method: Method, uri: axum::http::Uri) -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        format!(
            "no endpoint {method} {}: see / , /healthz, /v1/model, /v1/predict, /v1/log_density, /v1/density",
            uri.path()
        ),
    )
}

async fn index() -> Html<&'static str> {
    Html(PAGE)
}

async fn healthz() -> Json<serde_json::Value> {
    Json(serde_json::json!({ "status": "ok" }))
}

async fn model_info(State(state): State<Arc<AppState>>) -> Json<serde_json::Value> {
    Json(state.model_info.clone())
}

async fn example_png(State(state): State<Arc<AppState>>) -> Response {
    ([(header::CONTENT_TYPE, HeaderValue::from_static("image/png"))], state.example_png.clone()).into_response()
}

/// The query of `/v1/predict`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct PredictQuery {
    bbox: Option<String>,
    level: Option<u32>,
    top_k: Option<usize>,
    min_separation_deg: Option<f64>,
    refine: Option<bool>,
    samples: Option<usize>,
    seed: Option<u64>,
    plot: Option<String>,
    plot_level: Option<u32>,
    fast_level: Option<u32>,
}

/// The query of `/v1/density` and `/v1/log_density`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct DensityQuery {
    bbox: Option<String>,
    level: Option<u32>,
}

impl AppState {
    fn level(&self, level: Option<u32>, name: &str) -> Result<u32, ApiError> {
        // Without a level, predict's default, or the highest this server allows.
        let level = level.unwrap_or(DEFAULT_LEVEL.min(self.max_level));
        if level > self.max_level {
            return Err(ApiError::bad_request(format!(
                "{name}={level} is out of range: use 0 to {} (--max-level)",
                self.max_level
            )));
        }
        Ok(level)
    }

    /// Decodes the image (off the async threads), checks and applies the box.
    async fn image(&self, headers: &HeaderMap, body: Bytes, bbox: Option<&str>) -> Result<image::RgbImage, ApiError> {
        check_image_content_type(headers)?;
        let bbox = bbox.map(|b| hyperpose_workflows::predict::parse_bbox(b).map_err(|e| bad(format!("bbox: {e}"))));
        let bbox = bbox.transpose()?;
        let max_pixels = self.max_pixels;
        let decoded = tokio::task::spawn_blocking(move || decode_upload(&body, max_pixels))
            .await
            .map_err(|e| ApiError::internal(format!("decoding failed: {e}")))??;
        Ok(match bbox {
            None => decoded,
            Some(b) => {
                hyperpose_data::objects::check_bbox(b, decoded.width(), decoded.height())
                    .map_err(|e| bad(format!("bbox: {e}")))?;
                // The crop `hyperpose predict --bbox` takes (Predictor::preprocess).
                hyperpose_data::objects::fit_image(&decoded, Some(b), self.image_size())
            }
        })
    }

    fn image_size(&self) -> u32 {
        self.model_info["image_size"].as_u64().unwrap_or(0) as u32
    }

    /// Hands `image` to the worker and waits for its answer.
    async fn run(&self, image: image::RgbImage, level: u32, task: Task) -> Result<Output, ApiError> {
        let (reply, rx) = oneshot::channel();
        self.queue.submit(Job { image, level, task, reply })?;
        rx.await.map_err(|_| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "the model's worker has stopped"))?
    }

    /// `fut` within `--timeout-s`, else 503.
    async fn within<T>(&self, fut: impl std::future::Future<Output = Result<T, ApiError>>) -> Result<T, ApiError> {
        tokio::time::timeout(self.timeout, fut).await.unwrap_or_else(|_| {
            Err(ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                format!("the request took longer than {:.3} s (--timeout-s)", self.timeout.as_secs_f64()),
            ))
        })
    }
}

fn bad(message: String) -> ApiError {
    ApiError::bad_request(message)
}

async fn predict(
    State(state): State<Arc<AppState>>,
    Query(q): Query<PredictQuery>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Response, ApiError> {
    let level = state.level(q.level, "level")?;
    let defaults = PredictOptions::default();
    let sep = q.min_separation_deg.unwrap_or(defaults.min_separation_deg);
    if !(sep.is_finite() && sep >= 0.0) {
        return Err(bad(format!("min_separation_deg={sep}: expected a non-negative number of degrees")));
    }
    let options = PredictOptions {
        top_k: q.top_k.unwrap_or(defaults.top_k),
        min_separation_deg: sep,
        refine: q.refine.unwrap_or(false).then(hyperpose_metrics::RefineOptions::default),
    };
    let plot_level = match q.plot.as_deref() {
        None => {
            if q.plot_level.is_some() {
                return Err(bad("plot_level needs plot=svg".into()));
            }
            None
        }
        Some("svg") => Some(state.level(Some(q.plot_level.unwrap_or(DEFAULT_PLOT_LEVEL.min(level))), "plot_level")?),
        Some(other) => return Err(bad(format!("plot={other}: the only plot format is svg"))),
    };
    let samples = match q.samples {
        None | Some(0) => None,
        Some(n) if n > MAX_SAMPLES => return Err(bad(format!("samples={n}: at most {MAX_SAMPLES} per request"))),
        Some(n) => Some((n, q.seed.unwrap_or(0))),
    };
    let fast_level = match q.fast_level {
        None => None,
        Some(l) if !(3..=hyperpose_metrics::MAX_FINE_LEVEL).contains(&l) => {
            return Err(bad(format!("fast_level={l}: coarse to fine goes from level 2 down to a level from 3 to 7")))
        }
        Some(_) if plot_level.is_some() => return Err(bad("plot=svg needs the full grid, not fast_level".into())),
        Some(l) => Some(l),
    };
    let task = Task::Predict(PredictTask { options, plot_level, samples, fast_level });
    state
        .within(async {
            let image = state.image(&headers, body, q.bbox.as_deref()).await?;
            match state.run(image, level, task).await? {
                Output::Predict(p) => Ok(Json(*p).into_response()),
                Output::LogDensity(_) => Err(ApiError::internal("the worker answered another task")),
            }
        })
        .await
}

async fn density(
    State(state): State<Arc<AppState>>,
    Query(q): Query<DensityQuery>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Response, ApiError> {
    let level = state.level(q.level, "level")?;
    state
        .within(async {
            let image = state.image(&headers, body, q.bbox.as_deref()).await?;
            match state.run(image, level, Task::Density).await? {
                Output::LogDensity(v) => {
                    let npy = npy_f32(&v)?;
                    Ok((
                        [
                            (header::CONTENT_TYPE, HeaderValue::from_static("application/octet-stream")),
                            (
                                header::CONTENT_DISPOSITION,
                                HeaderValue::from_static("attachment; filename=\"density.npy\""),
                            ),
                        ],
                        npy,
                    )
                        .into_response())
                }
                Output::Predict(_) => Err(ApiError::internal("the worker answered another task")),
            }
        })
        .await
}

/// `values` as a NumPy `.npy` float32 array `[N]`, as `hyperpose predict --density-out` writes.
pub(crate) fn npy_f32(values: &[f32]) -> Result<Vec<u8>, ApiError> {
    use npyz::WriterBuilder;
    let fail = |e: std::io::Error| ApiError::internal(format!("cannot write the .npy answer: {e}"));
    let mut out = Vec::with_capacity(128 + 4 * values.len());
    let mut writer = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&[values.len() as u64])
        .writer(&mut out)
        .begin_nd()
        .map_err(fail)?;
    writer.extend(values.iter().copied()).map_err(fail)?;
    writer.finish().map_err(fail)?;
    Ok(out)
}

async fn log_density(
    State(state): State<Arc<AppState>>,
    Query(q): Query<DensityQuery>,
    mut form: Multipart,
) -> Result<Response, ApiError> {
    let level = state.level(q.level, "level")?;
    let mut image: Option<(HeaderMap, Bytes)> = None;
    let mut rotations: Option<Vec<Rotation3<f64>>> = None;
    let multipart = |e: axum::extract::multipart::MultipartError| {
        ApiError::new(e.status(), format!("cannot read the multipart form: {}", e.body_text()))
    };
    while let Some(field) = form.next_field().await.map_err(multipart)? {
        match field.name() {
            Some("image") => {
                let mut headers = HeaderMap::new();
                if let Some(t) = field.content_type().and_then(|t| HeaderValue::from_str(t).ok()) {
                    headers.insert(header::CONTENT_TYPE, t);
                }
                image = Some((headers, field.bytes().await.map_err(multipart)?));
            }
            Some("rotations") => {
                let text = field.text().await.map_err(multipart)?;
                rotations = Some(parse_rotations(&text)?);
            }
            Some(other) => return Err(bad(format!("unknown form field '{other}': expected image and rotations"))),
            None => return Err(bad("a form field without a name: expected image and rotations".into())),
        }
    }
    let (headers, body) = image.ok_or_else(|| bad("the form has no 'image' field (a PNG or JPEG file)".into()))?;
    let rotations = rotations.ok_or_else(|| {
        bad("the form has no 'rotations' field (a JSON array of 3×3 matrices or wxyz quaternions)".into())
    })?;
    state
        .within(async {
            let image = state.image(&headers, body, q.bbox.as_deref()).await?;
            match state.run(image, level, Task::LogDensity(rotations)).await? {
                Output::LogDensity(v) => {
                    Ok(Json(serde_json::json!({ "grid_level": level, "log_density": v })).into_response())
                }
                Output::Predict(_) => Err(ApiError::internal("the worker answered another task")),
            }
        })
        .await
}

/// Tolerance of the rotation check: matrices stored in float32 pass.
const ROTATION_TOLERANCE: f64 = 1e-4;

/// A JSON array of rotations, each a row-major 3×3 matrix (nested `[[..],[..],[..]]` or flat
/// 9 numbers) or a unit quaternion `[w, x, y, z]`; an entry that is not a rotation is a 400
/// naming its index.
pub fn parse_rotations(text: &str) -> Result<Vec<Rotation3<f64>>, ApiError> {
    let value: serde_json::Value = serde_json::from_str(text).map_err(|e| {
        bad(format!("rotations is not JSON ({e}): expected an array of 3×3 matrices or wxyz quaternions"))
    })?;
    let items = value.as_array().ok_or_else(|| bad("rotations must be a JSON array".into()))?;
    if items.is_empty() {
        return Err(bad("rotations is empty".into()));
    }
    if items.len() > MAX_ROTATIONS {
        return Err(bad(format!("{} rotations: at most {MAX_ROTATIONS} per request", items.len())));
    }
    items
        .iter()
        .enumerate()
        .map(|(i, item)| parse_rotation(item).map_err(|e| bad(format!("rotation {i}: {e}"))))
        .collect()
}

fn parse_rotation(item: &serde_json::Value) -> Result<Rotation3<f64>, String> {
    let numbers = |v: &serde_json::Value| -> Option<Vec<f64>> {
        v.as_array()?.iter().map(serde_json::Value::as_f64).collect::<Option<Vec<f64>>>()
    };
    let flat: Vec<f64> = match item.as_array() {
        Some(rows) if rows.len() == 3 && rows.iter().all(|r| r.is_array()) => {
            let rows: Option<Vec<Vec<f64>>> = rows.iter().map(numbers).collect();
            match rows {
                Some(rows) if rows.iter().all(|r| r.len() == 3) => rows.concat(),
                _ => return Err("a matrix needs 3 rows of 3 numbers".into()),
            }
        }
        Some(_) => numbers(item).ok_or("expected numbers")?,
        None => return Err(format!("expected a 3×3 matrix or a [w, x, y, z] quaternion, got {item}")),
    };
    match flat.len() {
        9 => {
            let m = so3_grid::from_row_major(&flat.clone().try_into().expect("nine numbers"));
            so3_grid::check_rotation(&m, ROTATION_TOLERANCE).map_err(|e| format!("not a rotation: {e}"))
        }
        4 => {
            let q = nalgebra::Quaternion::new(flat[0], flat[1], flat[2], flat[3]);
            let norm = q.norm();
            if !norm.is_finite() || (norm - 1.0).abs() > ROTATION_TOLERANCE {
                return Err(format!("the quaternion's norm is {norm}, not 1"));
            }
            Ok(nalgebra::UnitQuaternion::from_quaternion(q).to_rotation_matrix())
        }
        n => Err(format!("{n} numbers: expected 9 (row-major matrix) or 4 (quaternion w, x, y, z)")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotations_in_every_form_and_errors_name_the_index() {
        let r = parse_rotations("[[[1,0,0],[0,1,0],[0,0,1]], [1,0,0,0,1,0,0,0,1], [0,1,0,0]]").unwrap();
        assert_eq!(r.len(), 3);
        assert!((r[2].angle() - std::f64::consts::PI).abs() < 1e-12);
        let e = parse_rotations("[[1,0,0,0], [[1,0,0],[0,1,0],[0,0,2]]]").unwrap_err();
        assert!(e.message.contains("rotation 1") && e.message.contains("not a rotation"), "{e}");
        let e = parse_rotations("[[1,0,0,0,1,0,0,0,-1]]").unwrap_err();
        assert!(e.message.contains("rotation 0") && e.message.contains("reflection"), "{e}");
        assert!(parse_rotations("[[2,0,0,0]]").unwrap_err().message.contains("norm"));
        assert!(parse_rotations("{}").is_err());
        assert!(parse_rotations("[[1,2]]").unwrap_err().message.contains("2 numbers"));
    }

    #[test]
    fn a_handler_panic_is_a_500_json_error_and_the_router_goes_on() {
        use tower::ServiceExt;
        let predictor = crate::worker::tests::tiny_predictor();
        let service = crate::Service::start(predictor, &crate::ServeOptions::new("run")).unwrap();
        let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
        let call = |path: &str| {
            let req = axum::http::Request::get(path).body(axum::body::Body::empty()).unwrap();
            let r = rt.block_on(service.router().oneshot(req)).unwrap();
            let status = r.status();
            let body = rt.block_on(axum::body::to_bytes(r.into_body(), 1 << 20)).unwrap();
            (status, serde_json::from_slice::<serde_json::Value>(&body).unwrap())
        };
        let (status, body) = call("/test/panic");
        assert_eq!(status, StatusCode::INTERNAL_SERVER_ERROR);
        assert!(body["error"].as_str().unwrap().contains("a test handler panicked"), "{body}");
        assert_eq!(call("/healthz").0, StatusCode::OK);
        service.stop();
    }

    #[test]
    fn npy_answers_read_back() {
        let bytes = npy_f32(&[1.5, -2.0]).unwrap();
        let file = npyz::NpyFile::new(&bytes[..]).unwrap();
        assert_eq!(file.shape(), &[2]);
        assert_eq!(file.into_vec::<f32>().unwrap(), vec![1.5, -2.0]);
    }
}
