//! The model's one thread: it owns the [`Predictor`], takes jobs from a bounded queue, runs the
//! backbone once per batch of up to `batch` jobs that arrived within `batch_wait`, then each
//! job's density on its grid. Batch norm runs on its running statistics at inference, so an
//! image's features do not depend on the other images of its batch.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::http::StatusCode;
use candle_core::Tensor;
use hyperpose_metrics::GridDensity;
use hyperpose_model::predict::{PredictOptions, Predictor};
use hyperpose_viz::{DistributionPlot, Figure};
use hyperpose_workflows::predict::{quaternion_wxyz, ImagePrediction};
use nalgebra::Rotation3;
use so3_grid::HopfGrid;
use tokio::sync::oneshot;

use crate::error::{panic_message, ApiError};

/// The `image` field of a served prediction (`hyperpose predict` puts the file's path there).
pub const UPLOAD_NAME: &str = "upload";

/// What `/v1/predict` answers: `hyperpose predict --json`'s object (with `samples_wxyz` when
/// asked, as `predict --samples`), plus the plot when asked.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PredictResponse {
    /// The fields and numbers of `hyperpose predict --json`.
    #[serde(flatten)]
    pub prediction: ImagePrediction,
    /// The distribution plot (IPDF's Mollweide/Hopf figure) as an SVG document.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub plot_svg: Option<String>,
}

/// What a predict job reports beyond `hyperpose predict`'s fields.
#[derive(Debug, Clone)]
pub struct PredictTask {
    /// Modes, separation, refinement: as `hyperpose predict`'s flags.
    pub options: PredictOptions,
    /// Draw the plot from the density on this grid level.
    pub plot_level: Option<u32>,
    /// Draw this many rotations with this seed.
    pub samples: Option<(usize, u64)>,
    /// Coarse to fine down to this level instead of the job's full grid (`predict --fast-level`).
    pub fast_level: Option<u32>,
}

/// What a job computes from its image's features.
#[derive(Debug, Clone)]
pub enum Task {
    /// `hyperpose predict`'s report.
    Predict(PredictTask),
    /// Log densities at these rotations, normalised over the job's grid.
    LogDensity(Vec<Rotation3<f64>>),
    /// Log densities over the whole grid, in grid index order.
    Density,
    /// Panics on the worker, as a model bug would (tests only).
    #[cfg(test)]
    Panic,
}

/// A job's answer.
#[derive(Debug, Clone)]
pub enum Output {
    /// For [`Task::Predict`].
    Predict(Box<PredictResponse>),
    /// For [`Task::LogDensity`] and [`Task::Density`].
    LogDensity(Vec<f32>),
}

/// One request for the model: an image (already cropped to its box) at a grid level.
pub struct Job {
    /// The image; resized to the model's input as `hyperpose predict` resizes it.
    pub image: image::RgbImage,
    /// Grid level of the density.
    pub level: u32,
    /// What to compute.
    pub task: Task,
    /// Where the answer goes; a dropped receiver (timed-out request) skips the job.
    pub reply: oneshot::Sender<Result<Output, ApiError>>,
}

/// What the queue carries.
pub(crate) enum Message {
    Job(Job),
    Stop,
}

/// The sending side of the worker's bounded queue.
#[derive(Clone)]
pub struct Queue {
    tx: SyncSender<Message>,
    capacity: usize,
}

impl Queue {
    /// Queues `job`, or refuses it at once: 429 when the queue is full, 503 when the worker is
    /// gone.
    pub fn submit(&self, job: Job) -> Result<(), ApiError> {
        self.tx.try_send(Message::Job(job)).map_err(|e| match e {
            TrySendError::Full(_) => ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                format!("the model's queue is full ({} requests waiting, --queue): retry later", self.capacity),
            ),
            TrySendError::Disconnected(_) => {
                ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "the model's worker has stopped")
            }
        })
    }

    /// Asks the worker to stop once the jobs queued before this are done (blocks while the
    /// queue is full).
    pub(crate) fn stop(&self) {
        let _ = self.tx.send(Message::Stop);
    }
}

/// How the worker batches.
#[derive(Debug, Clone, Copy)]
pub struct BatchOptions {
    /// At most this many jobs per backbone forward.
    pub batch: usize,
    /// How long the first job of a batch waits for more.
    pub wait: Duration,
    /// Jobs waiting beyond the batch being computed.
    pub queue: usize,
}

/// Starts the worker thread on `predictor`. Flush-to-zero is a per-thread setting: the worker
/// takes the caller's, so that its numbers are those of `hyperpose predict` in the same process
/// setup.
pub fn start(predictor: Predictor, opts: BatchOptions) -> std::io::Result<(Queue, std::thread::JoinHandle<()>)> {
    let (tx, rx) = std::sync::mpsc::sync_channel(opts.queue.max(1));
    let flush = hyperpose_kernels::fpenv::flushing();
    let handle = std::thread::Builder::new().name("hyperpose-model".into()).spawn(move || {
        if flush {
            hyperpose_kernels::fpenv::flush_this_thread();
        }
        Worker { predictor, grids: HashMap::new() }.run(rx, opts);
    })?;
    Ok((Queue { tx, capacity: opts.queue.max(1) }, handle))
}

/// A grid and its rotations as float32 rows, built once per level.
struct GridEntry {
    grid: HopfGrid,
    rows: Vec<[f32; 9]>,
}

struct Worker {
    predictor: Predictor,
    grids: HashMap<u32, Arc<GridEntry>>,
}

impl Worker {
    fn run(mut self, rx: Receiver<Message>, opts: BatchOptions) {
        loop {
            let first = match rx.recv() {
                Ok(Message::Job(job)) => job,
                Ok(Message::Stop) | Err(_) => return,
            };
            let mut batch = vec![first];
            let mut stop = false;
            let until = Instant::now() + opts.wait;
            while batch.len() < opts.batch.max(1) {
                let left = until.saturating_duration_since(Instant::now());
                match rx.recv_timeout(left) {
                    Ok(Message::Job(job)) => batch.push(job),
                    Ok(Message::Stop) | Err(RecvTimeoutError::Disconnected) => {
                        stop = true;
                        break;
                    }
                    Err(RecvTimeoutError::Timeout) => break,
                }
            }
            self.run_batch(batch);
            if stop {
                return;
            }
        }
    }

    /// The backbone once for the batch, then each job; a panic fails its job (or, in the
    /// backbone, the batch) and the worker goes on.
    fn run_batch(&mut self, batch: Vec<Job>) {
        let jobs: Vec<Job> = batch.into_iter().filter(|j| !j.reply.is_closed()).collect();
        if jobs.is_empty() {
            return;
        }
        let features = catch_unwind(AssertUnwindSafe(|| self.features(&jobs)))
            .unwrap_or_else(|p| Err(ApiError::internal(format!("the model panicked: {}", panic_message(&*p)))));
        match features {
            Ok(features) => {
                for (i, job) in jobs.into_iter().enumerate() {
                    let out = catch_unwind(AssertUnwindSafe(|| self.run_job(&job, &features, i))).unwrap_or_else(|p| {
                        Err(ApiError::internal(format!("the model panicked: {}", panic_message(&*p))))
                    });
                    let _ = job.reply.send(out);
                }
            }
            Err(e) => {
                for job in jobs {
                    let _ = job.reply.send(Err(e.clone()));
                }
            }
        }
    }

    /// Features `[B, F]` of the batch's images, each resized as `Predictor::features` resizes.
    fn features(&self, jobs: &[Job]) -> Result<Tensor, ApiError> {
        batch_features(&self.predictor, jobs.iter().map(|j| &j.image))
    }

    fn grid(&mut self, level: u32) -> Result<Arc<GridEntry>, ApiError> {
        if let Some(g) = self.grids.get(&level) {
            return Ok(Arc::clone(g));
        }
        let grid = HopfGrid::new(level).map_err(|e| ApiError::bad_request(format!("level {level}: {e}")))?;
        let rows = grid.rotations_row_major_f32();
        let entry = Arc::new(GridEntry { grid, rows });
        self.grids.insert(level, Arc::clone(&entry));
        Ok(entry)
    }

    fn run_job(&mut self, job: &Job, features: &Tensor, i: usize) -> Result<Output, ApiError> {
        if let Task::Predict(PredictTask { fast_level: Some(level), options, samples, .. }) = &job.task {
            // `predict --fast-level` on the image alone, so the numbers are its own.
            let c2f = hyperpose_metrics::CoarseToFine { level: *level, ..hyperpose_metrics::CoarseToFine::default() };
            let p = self.predictor.predict_coarse_to_fine(&job.image, &c2f, options)?;
            let mut prediction = ImagePrediction::from_sparse(Path::new(UPLOAD_NAME), &p);
            if let Some((n, seed)) = samples {
                let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(*seed);
                prediction.samples_wxyz = Some(p.density.sample(*n, &mut rng).iter().map(quaternion_wxyz).collect());
            }
            return Ok(Output::Predict(Box::new(PredictResponse { prediction, plot_svg: None })));
        }
        let model = self.predictor.model();
        let prepared = model.prepare(&features.narrow(0, i, 1)?.contiguous()?)?;
        let entry = self.grid(job.level)?;
        let model = self.predictor.model();
        let logits = model.prepared_logits_on_grid(&prepared, &entry.grid, &entry.rows)?;
        let density = GridDensity::from_logits(logits).map_err(|e| ApiError::internal(e.to_string()))?;
        match &job.task {
            Task::Predict(t) => {
                let p = self.predictor.prediction_from(&prepared, &entry.grid, density, &t.options)?;
                let plot_svg = match t.plot_level {
                    None => None,
                    Some(level) if level == job.level => Some(plot(&entry.grid, p.density.logits(), &job.image)?),
                    Some(level) => {
                        let other = self.grid(level)?;
                        let model = self.predictor.model();
                        let logits = model.prepared_logits_on_grid(&prepared, &other.grid, &other.rows)?;
                        Some(plot(&other.grid, &logits, &job.image)?)
                    }
                };
                let mut prediction = ImagePrediction::new(Path::new(UPLOAD_NAME), job.level, &p);
                if let Some((n, seed)) = t.samples {
                    // The model library's sampler on the image alone: `predict --samples N --seed S`'s
                    // rotations.
                    let drawn = self.predictor.sample(&job.image, &entry.grid, n, seed)?;
                    prediction.samples_wxyz = Some(drawn.iter().map(quaternion_wxyz).collect());
                }
                Ok(Output::Predict(Box::new(PredictResponse { prediction, plot_svg })))
            }
            Task::LogDensity(rotations) => {
                let queries: Vec<[f32; 9]> = rotations.iter().map(so3_grid::to_row_major_f32).collect();
                let at = model.prepared_logits_at(&prepared, &queries)?;
                Ok(Output::LogDensity(
                    at.into_iter().map(|v| density.log_density_of_logit(f64::from(v)) as f32).collect(),
                ))
            }
            Task::Density => Ok(Output::LogDensity(density.log_densities_f32())),
            #[cfg(test)]
            Task::Panic => panic!("a test asked the worker to panic"),
        }
    }
}

/// Features `[B, F]` of `images` in one backbone forward, each image resized to the model's
/// input exactly as [`Predictor::features`] resizes one (so row `i` equals its features).
pub fn batch_features<'a>(
    predictor: &Predictor,
    images: impl ExactSizeIterator<Item = &'a image::RgbImage>,
) -> Result<Tensor, ApiError> {
    let s = predictor.image_size();
    let n = images.len();
    let plane = 3 * s * s;
    let mut buf = vec![0f32; n * plane];
    for (image, chunk) in images.zip(buf.chunks_mut(plane)) {
        let fitted = hyperpose_data::objects::fit_image(image, None, s as u32);
        hyperpose_data::loader::write_planar(&fitted, chunk);
    }
    let model = predictor.model();
    Ok(model.features(&model.images_tensor(&buf, n, s, s)?)?)
}

/// The distribution plot of `logits` on `grid` beside `image`, as `hyperpose predict --plot`
/// draws it, as SVG.
fn plot(grid: &HopfGrid, logits: &[f32], image: &image::RgbImage) -> Result<String, ApiError> {
    let plot = DistributionPlot::from_grid_log_density(grid, logits, &[], Some(image))
        .map_err(|e| ApiError::internal(format!("cannot draw the plot: {e}")))?;
    Ok(plot.to_svg_string())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use hyperpose_model::predict::Prediction;
    use hyperpose_model::{HeadConfig, ModelConfig, TrainConfig};
    use hyperpose_train::Trainer;

    pub(crate) fn tiny_predictor() -> Predictor {
        let cfg = TrainConfig {
            image_size: 32,
            model: ModelConfig { head: HeadConfig::Hyper { hidden: 8 }, ..ModelConfig::default() },
            ..TrainConfig::default()
        };
        let dir = tempfile::tempdir().unwrap();
        Trainer::new(cfg).unwrap().checkpoint(dir.path()).unwrap();
        Predictor::load(dir.path(), &candle_core::Device::Cpu).unwrap()
    }

    fn images() -> Vec<image::RgbImage> {
        (0..5u32)
            .map(|k| {
                image::RgbImage::from_fn(40 + 3 * k, 30 + k, |x, y| {
                    image::Rgb([(x * 7 + k * 40) as u8, (y * 11) as u8, (x * y + k) as u8])
                })
            })
            .collect()
    }

    #[test]
    fn batched_features_equal_one_image_features() {
        let predictor = tiny_predictor();
        let images = images();
        let batch = batch_features(&predictor, images.iter()).unwrap();
        for (i, image) in images.iter().enumerate() {
            let one: Vec<f32> = predictor.features(image).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let row: Vec<f32> = batch.narrow(0, i, 1).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            // Batch norm uses its running statistics, so only the convolutions' summation
            // order differs with the batch: float32 rounding, not a different function.
            for (a, b) in one.iter().zip(&row) {
                assert!((a - b).abs() <= 1e-5 * (1.0 + a.abs()), "image {i}: {a} vs {b}");
            }
        }
        // One image alone is the same computation as `Predictor::features`, bit for bit.
        let alone = batch_features(&predictor, images[..1].iter()).unwrap();
        let one: Vec<f32> = predictor.features(&images[0]).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(alone.flatten_all().unwrap().to_vec1::<f32>().unwrap(), one);
    }

    /// The same report up to float32 rounding of the features: the same grid rotations, log
    /// densities and entropy within 1e-5; with `exact`, the same JSON.
    pub(crate) fn assert_same_report(a: &serde_json::Value, b: &serde_json::Value, exact: bool) {
        if exact {
            assert_eq!(a, b);
            return;
        }
        let close = |x: &serde_json::Value, y: &serde_json::Value| {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() < 1e-5, "{x} vs {y}\n{a}\n{b}");
        };
        close(&a["entropy"], &b["entropy"]);
        assert_eq!(a["num_modes"], b["num_modes"]);
        let modes = |v: &serde_json::Value| -> Vec<serde_json::Value> {
            std::iter::once(v["mode"].clone()).chain(v["top_modes"].as_array().unwrap().iter().cloned()).collect()
        };
        let (ma, mb) = (modes(a), modes(b));
        assert_eq!(ma.len(), mb.len());
        for (x, y) in ma.iter().zip(&mb) {
            assert_eq!(x["rotation"], y["rotation"], "{a}\n{b}");
            assert_eq!(x["quaternion_wxyz"], y["quaternion_wxyz"]);
            close(&x["log_density"], &y["log_density"]);
        }
    }

    fn submit(queue: &Queue, image: image::RgbImage, task: Task) -> oneshot::Receiver<Result<Output, ApiError>> {
        let (reply, rx) = oneshot::channel();
        queue.submit(Job { image, level: 2, task, reply }).unwrap();
        rx
    }

    #[test]
    fn a_batch_gives_predictor_predict_numbers_and_survives_a_panic() {
        let predictor = tiny_predictor();
        let grid = HopfGrid::new(2).unwrap();
        let images = images();
        let options = PredictOptions { top_k: 3, ..PredictOptions::default() };
        let expected: Vec<Prediction> =
            images.iter().map(|im| predictor.predict(im, &grid, &options).unwrap()).collect();
        let opts = BatchOptions { batch: 8, wait: Duration::from_millis(200), queue: 16 };
        let (queue, handle) = start(predictor, opts).unwrap();
        let task = Task::Predict(PredictTask { options, plot_level: None, samples: None, fast_level: None });
        let mut waiting: Vec<_> = images.iter().map(|im| submit(&queue, im.clone(), task.clone())).collect();
        waiting.insert(2, submit(&queue, images[0].clone(), Task::Panic));
        let answers: Vec<_> = waiting.into_iter().map(|rx| rx.blocking_recv().unwrap()).collect();
        let err = answers[2].as_ref().unwrap_err();
        assert_eq!(err.status, StatusCode::INTERNAL_SERVER_ERROR);
        assert!(err.message.contains("panicked"), "{err}");
        let got: Vec<_> = answers
            .into_iter()
            .enumerate()
            .filter(|(i, _)| *i != 2)
            .map(|(_, a)| match a.unwrap() {
                Output::Predict(p) => p,
                other => panic!("{other:?}"),
            })
            .collect();
        for (p, e) in got.iter().zip(&expected) {
            let e = ImagePrediction::new(Path::new(UPLOAD_NAME), 2, e);
            let (p, e) = (serde_json::to_value(&p.prediction).unwrap(), serde_json::to_value(&e).unwrap());
            assert_same_report(&p, &e, false);
        }
        // The worker is still there after the panic.
        let rx = submit(&queue, images[1].clone(), Task::Density);
        match rx.blocking_recv().unwrap().unwrap() {
            Output::LogDensity(v) => assert_eq!(v.len(), grid.len()),
            other => panic!("{other:?}"),
        }
        queue.stop();
        handle.join().unwrap();
    }

    #[test]
    fn batches_of_one_give_predictor_predict_bit_for_bit() {
        let predictor = tiny_predictor();
        let grid = HopfGrid::new(2).unwrap();
        let images = images();
        let options = PredictOptions::default();
        let expected: Vec<Prediction> =
            images.iter().map(|im| predictor.predict(im, &grid, &options).unwrap()).collect();
        let (queue, handle) = start(predictor, BatchOptions { batch: 1, wait: Duration::ZERO, queue: 8 }).unwrap();
        let task = Task::Predict(PredictTask { options, plot_level: Some(1), samples: None, fast_level: None });
        let waiting: Vec<_> = images.iter().map(|im| submit(&queue, im.clone(), task.clone())).collect();
        for (rx, e) in waiting.into_iter().zip(&expected) {
            let Output::Predict(p) = rx.blocking_recv().unwrap().unwrap() else { panic!("not a prediction") };
            let e = ImagePrediction::new(Path::new(UPLOAD_NAME), 2, e);
            assert_same_report(&serde_json::to_value(&p.prediction).unwrap(), &serde_json::to_value(&e).unwrap(), true);
            assert!(p.plot_svg.unwrap().starts_with("<svg"));
        }
        queue.stop();
        handle.join().unwrap();
    }
}
