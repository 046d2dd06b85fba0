//! `hyperpose render`.

use hyperpose_render::Randomization;
use hyperpose_workflows::mesh::{parse_background, read_backgrounds, render_meshes, MeshRenderRequest};
use hyperpose_workflows::render::{render, RenderFormat, RenderRequest};
use std::path::PathBuf;

/// Render SYMSOL solids from uniformly random rotations and write them in the layout
/// `tfds build symmetric_solids` produces (`OUT/symmetric_solids/1.0.0/`: TFRecord shards,
/// dataset_info.json, features.json, label_shape.labels.txt), or with `--format folder` as a
/// folder dataset (PNG images, annotations.jsonl, objects.json with each solid's symmetry).
/// TensorFlow Datasets opens the first with `tfds.builder_from_directory`; every HyperPose
/// command reads both like real data, and the same seed gives the same examples in the same order.
///
/// With `--mesh FILE` (PLY or OBJ, repeatable) or `--bop DIR`, render your own objects instead:
/// one object per mesh, named after its file, as a folder dataset, with each object's rotation
/// symmetry found from its geometry and colours (`--symmetry auto`) or given. Add
/// `--randomize` (or the single flags) for images a model meant for a real camera needs.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output layout: tfds or folder (meshes: always folder).
    #[arg(long, value_enum, default_value_t = RenderFormat::Tfds)]
    pub format: RenderFormat,
    /// Shapes: `symsol1` (tet, cube, icosa, cone, cyl), `symsol2` (tetX, cylO, sphereX), `all`,
    /// or a comma-separated list of names such as `cube,cone`.
    #[arg(long, default_value = "all")]
    pub shapes: String,
    /// Training examples per shape or mesh [default: 45000 (SYMSOL's); 1000 for meshes].
    #[arg(long)]
    pub train: Option<usize>,
    /// Test examples per shape or mesh [default: 5000 (SYMSOL's); 100 for meshes].
    #[arg(long)]
    pub test: Option<usize>,
    /// Image side in pixels [default: 224 (SYMSOL's); 64 for meshes, which take 32 to 256].
    #[arg(long)]
    pub size: Option<u32>,
    /// Seed: example i of a shape is a pure function of (shape, seed, i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output data dir; `symmetric_solids/1.0.0` is created inside it and must not exist yet
    /// (tfds), or the dataset folder itself, which must not exist yet (folder, meshes).
    #[arg(long)]
    pub out: PathBuf,
    /// Print nothing but errors (no progress bar).
    #[arg(long, short)]
    pub quiet: bool,

    /// A mesh to render (.ply: ASCII or binary; .obj with its .mtl colours and textures); give
    /// it once per mesh. The object is named after the file.
    #[arg(long, value_name = "FILE", help_heading = "Meshes")]
    pub mesh: Vec<PathBuf>,
    /// A BOP dataset (or its models/ folder): render every models/obj_XXXXXX.ply with the
    /// symmetries declared in models_info.json, and report where the found ones disagree.
    #[arg(long, value_name = "DIR", help_heading = "Meshes")]
    pub bop: Option<PathBuf>,
    /// The objects' symmetry: auto (found from geometry and colours; docs/meshes.md), none,
    /// cyclic:N, dihedral:N, tet, cube, icosa, cone, cyl (about the mesh's z through its
    /// centroid), or FILE.json (one symmetry, or an object mapping object names to symmetries,
    /// in objects.json's forms).
    #[arg(long, default_value = "auto", help_heading = "Meshes")]
    pub symmetry: String,
    /// Tolerance of the symmetry search: how far a turned surface point may lie from the
    /// surface, as a fraction of the mesh's diameter.
    #[arg(long, default_value_t = 0.01, help_heading = "Meshes")]
    pub symmetry_tolerance: f64,
    /// Samples per pixel along each axis (anti-aliasing).
    #[arg(long, default_value_t = 3, help_heading = "Meshes")]
    pub supersample: u32,
    /// The preset for a real camera: noise backgrounds, light within 35° and ±25 %, size
    /// ±10 %, offset ±5 %, blur up to σ 1 px on a third of the images, pixel noise σ 3.
    /// The flags below override single parts of it.
    #[arg(long, help_heading = "Mesh randomisation")]
    pub randomize: bool,
    /// Background: white, black, noise, R,G,B or #RRGGBB [default: white; noise with --randomize].
    #[arg(long, help_heading = "Mesh randomisation")]
    pub background: Option<String>,
    /// Random crops of the PNG/JPEG images in this folder as backgrounds.
    #[arg(long, value_name = "DIR", help_heading = "Mesh randomisation", conflicts_with = "background")]
    pub backgrounds: Option<PathBuf>,
    /// The light direction turns by up to this many degrees per image.
    #[arg(long, value_name = "DEG", help_heading = "Mesh randomisation")]
    pub light_jitter: Option<f64>,
    /// The light's intensity varies by up to this fraction (0.25: ±25 %).
    #[arg(long, help_heading = "Mesh randomisation")]
    pub intensity_jitter: Option<f64>,
    /// The object's size varies by up to this fraction.
    #[arg(long, help_heading = "Mesh randomisation")]
    pub scale_jitter: Option<f64>,
    /// The object moves by up to this fraction of the image width along each axis.
    #[arg(long, help_heading = "Mesh randomisation")]
    pub offset_jitter: Option<f64>,
    /// Chance that an image is blurred (Gaussian, σ up to --blur-sigma).
    #[arg(long, help_heading = "Mesh randomisation")]
    pub blur: Option<f64>,
    /// Largest blur σ in pixels.
    #[arg(long, help_heading = "Mesh randomisation")]
    pub blur_sigma: Option<f64>,
    /// Standard deviation of Gaussian pixel noise, in 0–255 units.
    #[arg(long, help_heading = "Mesh randomisation")]
    pub noise: Option<f64>,
}

/// Renders the dataset.
pub fn run(a: Args) -> anyhow::Result<()> {
    if !a.mesh.is_empty() || a.bop.is_some() {
        return run_meshes(a);
    }
    render(&RenderRequest {
        format: a.format,
        shapes: a.shapes,
        train: a.train.unwrap_or(45_000),
        test: a.test.unwrap_or(5_000),
        size: a.size.unwrap_or(224),
        seed: a.seed,
        out: a.out,
        progress: !a.quiet,
    })
}

fn run_meshes(a: Args) -> anyhow::Result<()> {
    let mut randomization = if a.randomize { Randomization::camera() } else { Randomization::none() };
    if let Some(b) = &a.background {
        randomization.background = parse_background(b)?;
    }
    if let Some(dir) = &a.backgrounds {
        randomization.background = read_backgrounds(dir)?;
    }
    let set = |slot: &mut f64, v: Option<f64>| {
        if let Some(v) = v {
            *slot = v;
        }
    };
    set(&mut randomization.light_deg, a.light_jitter);
    set(&mut randomization.intensity, a.intensity_jitter);
    set(&mut randomization.scale, a.scale_jitter);
    set(&mut randomization.offset, a.offset_jitter);
    set(&mut randomization.blur_prob, a.blur);
    set(&mut randomization.blur_sigma, a.blur_sigma);
    set(&mut randomization.noise, a.noise);
    if a.blur.is_some_and(|p| p > 0.0) && a.blur_sigma.is_none() && randomization.blur_sigma == 0.0 {
        randomization.blur_sigma = 1.0;
    }
    let defaults = MeshRenderRequest::new(&a.out);
    let summary = render_meshes(&MeshRenderRequest {
        meshes: a.mesh,
        bop: a.bop,
        symmetry: a.symmetry,
        tolerance: a.symmetry_tolerance,
        train: a.train.unwrap_or(defaults.train),
        test: a.test.unwrap_or(defaults.test),
        size: a.size.unwrap_or(defaults.size),
        seed: a.seed,
        supersample: a.supersample,
        randomization,
        progress: !a.quiet,
        ..defaults
    })?;
    if a.quiet {
        return Ok(());
    }
    for o in &summary.objects {
        println!("{}: {} ({} vertices, {} triangles)", o.name, o.description, o.vertices, o.triangles);
    }
    Ok(())
}
