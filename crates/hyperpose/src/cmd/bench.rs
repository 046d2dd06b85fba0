//! `hyperpose bench`.

use hyperpose_workflows::bench::{conv_lines, density_line, parity_line, train_step_lines, StepSpec};

/// Time a training step or a grid density; prints `{"median_s": …, …}`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// What to time.
    #[command(subcommand)]
    pub what: What,
}

/// The model of a timed step.
#[derive(clap::Args, Debug)]
pub struct ModelFlags {
    /// Backbone (resnet18, resnet34, resnet50, resnet101).
    #[arg(long, default_value = "resnet18")]
    backbone: String,
    /// Channels of the backbone's first stage (64 is torchvision's ResNet; the model config's
    /// `backbone_width`).
    #[arg(long, default_value_t = hyperpose_model::resnet::TORCHVISION_WIDTH)]
    backbone_width: usize,
    /// Image side in pixels.
    #[arg(long, default_value_t = 64)]
    size: usize,
    /// Head: hyper or ipdf.
    #[arg(long, default_value = "hyper")]
    head: String,
    /// The head's width: the generated MLP's hidden layer (hyper; the model config's
    /// `[model.head] hidden`) or each dense layer (ipdf) [default: 256, the paper's].
    #[arg(long)]
    hidden: Option<usize>,
}

impl ModelFlags {
    fn spec(self, batch: usize, queries: usize, device: String) -> StepSpec {
        let ModelFlags { backbone, backbone_width, size, head, hidden } = self;
        StepSpec { backbone, backbone_width, size, batch, queries, head, hidden, device, query_mode: "random".into() }
    }
}

/// The benchmarks.
#[derive(clap::Subcommand, Debug)]
pub enum What {
    /// One training step (forward, backward, Adam) on random images.
    TrainStep {
        /// The model.
        #[command(flatten)]
        model: ModelFlags,
        /// Batch size.
        #[arg(long, default_value_t = 16)]
        batch: usize,
        /// Queries per image.
        #[arg(long, default_value_t = 4096)]
        queries: usize,
        /// How the queries are drawn: random (one by one) or klein (in groups of four a
        /// half-turn apart, the generated MLP's first layer once per group; the config's
        /// `query_mode`).
        #[arg(long, default_value = "random")]
        query_mode: String,
        /// Timed steps (after one warm-up step).
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// Device: cpu or cuda.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Layer implementation: fused (HyperPose's CPU kernels) or candle (reference).
        #[arg(long, default_value = "fused")]
        kernels: String,
        /// Also print one JSON line per profiled region (ops and coarse phases) per step.
        #[arg(long)]
        profile: bool,
    },
    /// Log density of one image over a Hopf grid (default level 5: 2.36 M rotations).
    Density {
        /// Grid level (0–6).
        #[arg(long, default_value_t = 5)]
        level: u32,
        /// Timed runs.
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// Device: cpu or cuda.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Time a trained run instead of the default model, through the library's inference
        /// entry point (`Predictor`: preprocessing, features, the grid, normalisation), as
        /// the Python package's `Model.predict` runs it.
        #[arg(long)]
        checkpoint: Option<std::path::PathBuf>,
    },
    /// One training step and one grid density on two devices (or layer implementations) from
    /// the same weights, batch and queries: the loss, every gradient and the log density
    /// compared, as one JSON line (`loss_rel_diff`, `grad_rel_diff` with `worst_param`,
    /// `density_max_abs_diff`). `--device cuda` checks the GPU against the CPU; on a CPU-only
    /// build, `--device cpu --kernels candle` checks the fused CPU kernels.
    Parity {
        /// The model.
        #[command(flatten)]
        model: ModelFlags,
        /// Batch size.
        #[arg(long, default_value_t = 8)]
        batch: usize,
        /// Queries per image.
        #[arg(long, default_value_t = 1024)]
        queries: usize,
        /// The device compared with the reference: cpu or cuda.
        #[arg(long, default_value = "cuda")]
        device: String,
        /// Its layer implementation: fused or candle (off the CPU, candle's ops run either way).
        #[arg(long, default_value = "candle")]
        kernels: String,
        /// The reference device.
        #[arg(long, default_value = "cpu")]
        reference_device: String,
        /// The reference's layer implementation.
        #[arg(long, default_value = "fused")]
        reference_kernels: String,
        /// Grid level of the density comparison (5: 2.36 M rotations).
        #[arg(long, default_value_t = 3)]
        level: u32,
    },
    /// Each of ResNet-18's convolution shapes, forward and backward, in each layout asked
    /// for: one JSON line per shape and layout with the kernels that ran it (`kernel`), the
    /// median seconds (`forward_s`, `backward_s`) and the dense forward GFLOP/s. The
    /// layouts: auto (what training uses), batched and per-image (im2col + gemm), direct and
    /// lanes (the AVX2 kernels; where they do not apply, per-image and batched run).
    Conv {
        /// Channels of the first stage (64: torchvision's; the tuned config's is 32).
        #[arg(long, default_value_t = hyperpose_model::resnet::TORCHVISION_WIDTH)]
        backbone_width: usize,
        /// Image side in pixels.
        #[arg(long, default_value_t = 64)]
        size: usize,
        /// Batch size.
        #[arg(long, default_value_t = 16)]
        batch: usize,
        /// Timed passes per shape and layout (after one warm-up).
        #[arg(long, default_value_t = 20)]
        runs: usize,
        /// Comma-separated layouts: auto, batched, per-image, direct, lanes.
        #[arg(long, default_value = "auto,per-image,batched")]
        layouts: String,
    },
    /// `hyperpose serve` under load: the server in this process on 127.0.0.1:0, `/v1/predict`
    /// from 1, 4 and 16 concurrent clients, one JSON line per client count (requests/s, p50
    /// and p99 latency in ms), and a line for the Predictor called image after image.
    Serve {
        /// Run folder written by `hyperpose train`.
        #[arg(long)]
        checkpoint: std::path::PathBuf,
        /// Requests per client count (and for the direct line).
        #[arg(long, default_value_t = 200)]
        requests: usize,
        /// Comma-separated numbers of concurrent clients.
        #[arg(long, default_value = "1,4,16", value_delimiter = ',')]
        clients: Vec<usize>,
        /// Grid level of each request.
        #[arg(long, default_value_t = hyperpose_serve::DEFAULT_LEVEL)]
        level: u32,
        /// The server's batching and limits.
        #[command(flatten)]
        server: super::serve::ServerFlags,
    },
    /// The SYMSOL-lite benchmark (docs/results.md): HyperPosePDF against IPDF at an equal
    /// wall-clock budget; JSON, a Markdown table and side-by-side plots.
    Quality(super::quality::Args),
}

/// Runs the benchmark and prints its JSON lines.
pub fn run(args: Args) -> anyhow::Result<()> {
    let lines = match args.what {
        What::Quality(a) => return super::quality::run(a),
        What::Serve { checkpoint, requests, clients, level, server } => {
            let opts =
                hyperpose_serve::bench::BenchOptions { serve: server.options(checkpoint)?, requests, clients, level };
            return hyperpose_serve::bench::bench_serve(&opts, |line| println!("{line}"));
        }
        What::Parity { model, batch, queries, device, kernels, reference_device, reference_kernels, level } => {
            let spec = model.spec(batch, queries, device);
            vec![parity_line(&spec, &kernels, (&reference_device, &reference_kernels), level)?]
        }
        What::TrainStep { model, batch, queries, query_mode, runs, device, kernels, profile } => {
            let spec = StepSpec { query_mode, ..model.spec(batch, queries, device) };
            train_step_lines(&spec, runs, &kernels, profile)?
        }
        What::Conv { backbone_width, size, batch, runs, layouts } => {
            conv_lines(backbone_width, size, batch, runs, &layouts)?
        }
        What::Density { level, runs, device, checkpoint } => {
            vec![density_line(level, runs, &device, checkpoint.as_deref())?]
        }
    };
    for line in lines {
        println!("{line}");
    }
    Ok(())
}
