//! Batching: seeded shuffling, decoding and resizing on worker threads, batches as plain arrays.
//!
//! # Determinism and resuming
//!
//! Every source is turned into an *index* (one small entry per example: a shard offset, an
//! image path, a box), built once in [`Loader::new`]. The training stream is the concatenation
//! of epochs; epoch `e` visits the index in a permutation drawn from ChaCha8 seeded by
//! `(config.seed, e)`. Item `p` of the stream (batch `p / batch_size`, slot `p % batch_size`)
//! is therefore a pure function of the source, the seed and `p`, so a loader created with
//! `start_batch = k` yields exactly the batches `k, k+1, …` of an uninterrupted run, without
//! reading the batches before `k`. With `shuffle_buffer == 0` epochs are in index (file) order;
//! any other value shuffles each whole epoch (a full permutation is better than a buffer and
//! costs only the index).
//!
//! Sources:
//! - `Synthetic`: item `p` is `render::synthetic_example(shapes[p % shapes.len()], seed', p,
//!   image_size)`, shapes cycling in the given order, with `seed' = source.seed ^
//!   config.seed.rotate_left(32)`; rendered directly at `image_size`.
//! - `Symsol`: TFDS folder (records read by offset, both CRCs checked) or raw layout (images
//!   by name, rendering rotations kept in the index).
//! - `Pascal3d`: real crops, and with `synthetic` a RenderForCNN folder mixed in: item `p` is
//!   real with probability `real_fraction` (a seeded coin per `p`), and each pool is itself an
//!   endless shuffled stream indexed by `p`, so mixing keeps the O(1) resume.
//!
//! Labels: SYMSOL shape labels; Pascal3D+ class indices in [`crate::pascal3d::CLASSES`].

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;

use image::RgbImage;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::augment::{self, InPlaneRotation, Mirror};
use crate::error::{DataError, Location};
use crate::objects::ObjectInstance;
use crate::pascal3d::{self, Annotation, SyntheticImage};
use crate::symsol::{self, check_rotation, decode_image};
use crate::tfrecord::{self, RecordReader};
pub use crate::Split;
use crate::{Batch, Example, Shape};

/// Where examples come from.
#[derive(Debug, Clone)]
pub enum DataSource {
    /// SYMSOL renders made on the fly by [`crate::render::synthetic_example`].
    Synthetic {
        /// Shapes, cycled through in this order.
        shapes: Vec<Shape>,
        /// Render seed.
        seed: u64,
    },
    /// SYMSOL from disk (TFDS folder, raw folder or raw zip).
    Symsol {
        /// The dataset path.
        path: PathBuf,
        /// Split.
        split: Split,
        /// Shapes to keep.
        shapes: Vec<Shape>,
    },
    /// Pascal3D+ 1.1.
    Pascal3d {
        /// The Pascal3D+ root (with `Annotations/`, `Images/`, …).
        path: PathBuf,
        /// Split.
        split: Split,
        /// Class names to keep (see [`pascal3d::CLASSES`]).
        classes: Vec<String>,
        /// A RenderForCNN folder to mix in (training).
        synthetic: Option<PathBuf>,
        /// Fraction of real images when `synthetic` is given (IPDF: 0.25).
        real_fraction: f32,
    },
    /// A folder dataset of your own objects ([`crate::folder`]).
    Folder {
        /// The folder with `annotations.jsonl`.
        path: PathBuf,
        /// Split.
        split: Split,
        /// Object names to keep (empty: all).
        objects: Vec<String>,
    },
    /// A BOP dataset ([`crate::bop`]).
    Bop {
        /// The dataset folder (with `models/` and split folders) or a split folder.
        path: PathBuf,
        /// The split folder's name (`test`, `train_pbr`, …, or `train`/`test`: see
        /// [`crate::bop::find_split`]).
        split: String,
        /// Object ids to keep (empty: all).
        objects: Vec<u32>,
        /// Keep instances with at least this visible fraction (BOP's `visib_fract`; 0.1).
        min_visib_fract: f64,
    },
}

impl DataSource {
    /// The source's kind, for messages: `synthetic`, `symsol`, `pascal3d`, `folder` or `bop`.
    pub fn kind(&self) -> &'static str {
        match self {
            DataSource::Synthetic { .. } => "synthetic",
            DataSource::Symsol { .. } => "symsol",
            DataSource::Pascal3d { .. } => "pascal3d",
            DataSource::Folder { .. } => "folder",
            DataSource::Bop { .. } => "bop",
        }
    }
}

/// Loader settings.
#[derive(Debug, Clone)]
pub struct LoaderConfig {
    /// Images per batch.
    pub batch_size: usize,
    /// Output side in pixels; sources of another size are resized (triangle filter).
    pub image_size: usize,
    /// Shuffle seed.
    pub seed: u64,
    /// 0: file order; otherwise full per-epoch shuffles (see the module docs).
    pub shuffle_buffer: usize,
    /// Decoding threads (0: one per core).
    pub workers: usize,
    /// First batch to yield (to resume a run).
    pub start_batch: u64,
    /// How many times each example of label `ℓ` (a [`Shape::label`] or a Pascal3D+ class
    /// index) appears in an epoch: `label_repeats[ℓ]`, 1 past the end of the list; empty: every
    /// example once. Oversampling a class this way keeps the epoch a permutation (every
    /// repeat is visited once per epoch) and keeps resuming O(1). 0 is refused (leave a
    /// shape or class out of the selection instead), and so is more than [`MAX_LABEL_REPEAT`].
    pub label_repeats: Vec<u32>,
    /// In-plane turns of the training images, their labels turned with them
    /// ([`crate::augment`]): item `p`'s angle is [`InPlaneRotation::angle`] of `(seed, p)`, so
    /// resuming still yields the uninterrupted run's batches. The default turns nothing.
    pub in_plane_rotation: InPlaneRotation,
    /// Mirror images of the training images, their labels mirrored with them
    /// ([`crate::augment::Mirror`]), before any in-plane turn: item `p` is mirrored when
    /// [`Mirror::flips`] of `(seed, p)` says so. HyperPose's own SYMSOL renders only, on the fly or
    /// written by [`symsol::write_tfds`] (the label's mirror needs the renderer's object frames
    /// and light). The default mirrors nothing.
    pub mirror: Mirror,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        LoaderConfig {
            batch_size: 16,
            image_size: 224,
            seed: 0,
            shuffle_buffer: 1,
            workers: 0,
            start_batch: 0,
            label_repeats: Vec::new(),
            in_plane_rotation: InPlaneRotation::None,
            mirror: Mirror::None,
        }
    }
}

/// One loaded item: image at the target size, rendering rotation, label.
type Item = (RgbImage, [f32; 9], u8);

/// Random access to the examples of a source.
trait Index: Send + Sync {
    fn len(&self) -> usize;
    fn load(&self, i: usize, size: u32) -> Result<Item, DataError>;
    /// The label of entry `i`, known from the index alone (no image is read).
    fn label(&self, i: usize) -> u8;
}

/// The largest [`LoaderConfig::label_repeats`] entry: every repeat is an index entry, so a
/// typo such as 1e9 must be an error, not an exhausted memory.
pub const MAX_LABEL_REPEAT: u32 = 1000;

/// An index whose entries of some labels appear several times (see
/// [`LoaderConfig::label_repeats`]).
struct Repeated {
    inner: Arc<dyn Index>,
    /// Entry → entry of `inner`, repeats adjacent (the epoch's permutation mixes them).
    map: Vec<u32>,
}

impl Repeated {
    /// `inner` itself when every repeat is 1, so that an unweighted run reads exactly the
    /// stream it always read.
    fn wrap(inner: Arc<dyn Index>, repeats: &[u32]) -> Arc<dyn Index> {
        if repeats.iter().all(|&r| r == 1) {
            return inner;
        }
        let map = (0..inner.len())
            .flat_map(|i| std::iter::repeat_n(i as u32, repeat_of(repeats, inner.label(i)) as usize))
            .collect();
        Arc::new(Repeated { inner, map })
    }
}

/// `repeats[label]`, or 1 past the end of the list.
fn repeat_of(repeats: &[u32], label: u8) -> u32 {
    repeats.get(usize::from(label)).copied().unwrap_or(1)
}

impl Index for Repeated {
    fn len(&self) -> usize {
        self.map.len()
    }

    fn load(&self, i: usize, size: u32) -> Result<Item, DataError> {
        self.inner.load(self.map[i] as usize, size)
    }

    fn label(&self, i: usize) -> u8 {
        self.inner.label(self.map[i] as usize)
    }
}

fn resize(img: RgbImage, size: u32) -> RgbImage {
    if img.width() == size && img.height() == size {
        img
    } else {
        image::imageops::resize(&img, size, size, image::imageops::FilterType::Triangle)
    }
}

/// TFDS shards: records found by offset.
struct TfdsIndex {
    shards: Vec<(PathBuf, File)>,
    /// (shard, byte offset, record index, shape label).
    items: Vec<(u32, u64, u64, u8)>,
}

impl TfdsIndex {
    fn build(path: &Path, split: Split, shapes: &[Shape]) -> Result<TfdsIndex, DataError> {
        let dir = symsol::TfdsDir::open(path)?;
        let shards = dir.shards(split)?;
        let per_shard: Vec<Vec<(u32, u64, u64, u8)>> = shards
            .par_iter()
            .enumerate()
            .map(|(s, shard)| {
                let mut reader = RecordReader::open(&shard.path)?;
                let mut items = Vec::new();
                loop {
                    let (index, offset) = (reader.next_index(), reader.next_offset());
                    let Some(record) = reader.next() else { break };
                    let record = record?;
                    let at = Location::record(&shard.path, index);
                    let ex = crate::example::TfExample::decode(&record)
                        .map_err(|e| DataError::format(at.clone(), e.to_string()))?;
                    let shape = symsol::record_label(&ex, &at)?;
                    if shapes.contains(&shape) {
                        items.push((s as u32, offset, index, shape.label()));
                    }
                }
                if let Some(expected) = shard.expected_len {
                    if expected != reader.next_index() {
                        return Err(DataError::Truncated {
                            at: Location::file(&shard.path),
                            detail: format!("{} records, dataset_info.json says {expected}", reader.next_index()),
                        });
                    }
                }
                Ok(items)
            })
            .collect::<Result<_, DataError>>()?;
        let files = shards
            .iter()
            .map(|s| File::open(&s.path).map(|f| (s.path.clone(), f)).map_err(|e| DataError::io(&s.path, e)))
            .collect::<Result<_, _>>()?;
        Ok(TfdsIndex { shards: files, items: per_shard.into_iter().flatten().collect() })
    }
}

impl Index for TfdsIndex {
    fn len(&self) -> usize {
        self.items.len()
    }

    fn load(&self, i: usize, size: u32) -> Result<Item, DataError> {
        let (s, offset, index, _) = self.items[i];
        let (path, file) = &self.shards[s as usize];
        let bytes = tfrecord::read_record_at(file, path, offset, index)?;
        let raw = symsol::parse_record(&bytes, Location::record(path, index))?;
        let (img, rot) = raw.decode_for_training()?;
        Ok((resize(img, size), so3_grid::to_row_major_f32(&rot), raw.shape.label()))
    }

    fn label(&self, i: usize) -> u8 {
        self.items[i].3
    }
}

/// Where a raw-layout image lives.
enum RawImage {
    File(PathBuf),
    /// A member of the zip: (display path, data offset, compressed size, deflated).
    Zip(PathBuf, u64, u64, bool),
}

/// Raw layout: images by name, rendering rotations in memory.
struct RawIndex {
    zip: Option<File>,
    items: Vec<(RawImage, [f64; 9], Shape)>,
}

impl RawIndex {
    fn build(path: &Path, split: Split, shapes: &[Shape]) -> Result<RawIndex, DataError> {
        // One pass over the rotation arrays keeps only the rendering rotation (row element 0);
        // the images themselves are not read here.
        let layout = symsol::RawLayout::open(path)?;
        let zip_members = if path.is_file() { Some(zip_offsets(path)?) } else { None };
        let mut items = Vec::new();
        for r in layout.records_rotations_only(split, shapes)? {
            let (name, rotation, shape) = r?;
            let image = match &zip_members {
                None => RawImage::File(name),
                Some(members) => {
                    let member = name.to_string_lossy().into_owned();
                    let &(start, size, deflated) = members.get(&member).ok_or_else(|| {
                        DataError::format(Location::file(path.join(&member)), "image member missing from the zip")
                    })?;
                    RawImage::Zip(path.join(&member), start, size, deflated)
                }
            };
            items.push((image, rotation, shape));
        }
        let zip = if path.is_file() { Some(File::open(path).map_err(|e| DataError::io(path, e))?) } else { None };
        Ok(RawIndex { zip, items })
    }
}

/// Member name → (data offset, compressed size, deflated) for every member of a zip.
fn zip_offsets(path: &Path) -> Result<std::collections::HashMap<String, (u64, u64, bool)>, DataError> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| DataError::format(Location::file(path), e.to_string()))?;
    let mut out = std::collections::HashMap::new();
    for i in 0..zip.len() {
        let f = zip.by_index(i).map_err(|e| DataError::format(Location::file(path), e.to_string()))?;
        let name = f.name().map_err(|e| DataError::format(Location::file(path), e.to_string()))?.into_owned();
        if let Some(start) = f.data_start() {
            out.insert(name, (start, f.compressed_size(), f.compression() == zip::CompressionMethod::Deflated));
        }
    }
    Ok(out)
}

impl Index for RawIndex {
    fn len(&self) -> usize {
        self.items.len()
    }

    fn load(&self, i: usize, size: u32) -> Result<Item, DataError> {
        let (image, rotation, shape) = &self.items[i];
        let (bytes, at) = match image {
            RawImage::File(p) => (std::fs::read(p).map_err(|e| DataError::io(p, e))?, Location::file(p)),
            RawImage::Zip(p, start, len, deflated) => {
                let file = self.zip.as_ref().expect("zip items only with a zip");
                let mut raw = vec![0u8; *len as usize];
                read_exact_at(file, &mut raw, *start).map_err(|e| DataError::io(p, e))?;
                let bytes = if *deflated {
                    let mut out = Vec::new();
                    flate2::read::DeflateDecoder::new(&raw[..])
                        .read_to_end(&mut out)
                        .map_err(|e| DataError::Image { at: Location::file(p), detail: e.to_string() })?;
                    out
                } else {
                    raw
                };
                (bytes, Location::file(p))
            }
        };
        let img = decode_image(&bytes, &at)?;
        let rot = check_rotation(rotation, &at)?;
        Ok((resize(img, size), so3_grid::to_row_major_f32(&rot), shape.label()))
    }

    fn label(&self, i: usize) -> u8 {
        self.items[i].2.label()
    }
}

fn read_exact_at(file: &File, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        std::os::unix::fs::FileExt::read_exact_at(file, buf, offset)
    }
    #[cfg(not(unix))]
    {
        use std::io::{Seek, SeekFrom};
        let mut f = file.try_clone()?;
        f.seek(SeekFrom::Start(offset))?;
        f.read_exact(buf)
    }
}

/// Pascal3D+ real objects.
struct PascalIndex {
    items: Vec<Annotation>,
}

impl Index for PascalIndex {
    fn len(&self) -> usize {
        self.items.len()
    }

    fn load(&self, i: usize, size: u32) -> Result<Item, DataError> {
        let a = &self.items[i];
        let label = pascal3d::class_label(&a.class).expect("classes are validated");
        Ok((pascal3d::load_crop(a, size)?, so3_grid::to_row_major_f32(&a.rotation), label))
    }

    fn label(&self, i: usize) -> u8 {
        pascal3d::class_label(&self.items[i].class).expect("classes are validated")
    }
}

/// RenderForCNN images (already cropped to the object: resized whole).
struct SyntheticIndex {
    items: Vec<SyntheticImage>,
}

impl Index for SyntheticIndex {
    fn len(&self) -> usize {
        self.items.len()
    }

    fn load(&self, i: usize, size: u32) -> Result<Item, DataError> {
        let s = &self.items[i];
        let label = pascal3d::class_label(&s.class).expect("classes are validated");
        Ok((resize(pascal3d::load_image(&s.path)?, size), so3_grid::to_row_major_f32(&s.rotation), label))
    }

    fn label(&self, i: usize) -> u8 {
        pascal3d::class_label(&self.items[i].class).expect("classes are validated")
    }
}

/// Boxed object instances (folder and BOP datasets); labels are indices into the dataset's
/// sorted object list.
struct ObjectsIndex {
    items: Vec<ObjectInstance>,
    labels: Vec<u8>,
}

impl ObjectsIndex {
    /// `all` lists every object of the dataset (sorted), so a label does not depend on the
    /// selection.
    fn new(items: Vec<ObjectInstance>, all: &[String], dataset: &Path) -> Result<ObjectsIndex, DataError> {
        if all.len() > 256 {
            return Err(DataError::Config(format!(
                "{}: {} objects; HyperPose labels at most 256 (select some with --objects)",
                dataset.display(),
                all.len()
            )));
        }
        let labels = items
            .iter()
            .map(|i| all.iter().position(|n| *n == i.object).map(|p| p as u8))
            .collect::<Option<Vec<u8>>>()
            .ok_or_else(|| DataError::Config(format!("{}: an instance's object is not listed", dataset.display())))?;
        Ok(ObjectsIndex { items, labels })
    }
}

impl Index for ObjectsIndex {
    fn len(&self) -> usize {
        self.items.len()
    }

    fn load(&self, i: usize, size: u32) -> Result<Item, DataError> {
        let inst = &self.items[i];
        Ok((inst.load(size)?, so3_grid::to_row_major_f32(&inst.rotation), self.labels[i]))
    }

    fn label(&self, i: usize) -> u8 {
        self.labels[i]
    }
}

/// Instances of a source and every object name of its dataset (sorted).
pub type Instances = (Vec<ObjectInstance>, Vec<String>);

/// The instances of a folder or BOP source and every object name of its dataset (sorted, so a
/// name's index is its label whatever the selection); `None` for other sources.
pub fn object_instances(source: &DataSource) -> Result<Option<Instances>, DataError> {
    Ok(match source {
        DataSource::Folder { path, split, objects } => Some(crate::folder::index(path, *split, objects)?),
        DataSource::Bop { path, split, objects, min_visib_fract } => {
            let options = crate::bop::BopOptions {
                objects: objects.clone(),
                min_visib_fract: *min_visib_fract,
                ..crate::bop::BopOptions::default()
            };
            let index = crate::bop::index(path, split, &options)?;
            let names = index.groups.keys().map(|&id| crate::bop::object_name(id)).collect();
            Some((index.object_instances(), names))
        }
        _ => None,
    })
}

/// A seeded endless stream over an index: item `p` → index entry.
struct Stream {
    len: usize,
    seed: u64,
    shuffle: bool,
}

impl Stream {
    fn permutation(&self, epoch: u64) -> Vec<u32> {
        let mut perm: Vec<u32> = (0..self.len as u32).collect();
        if self.shuffle {
            let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
            rng.set_stream(epoch);
            perm.shuffle(&mut rng);
        }
        perm
    }
}

/// Caches the current epoch's permutation (the producer thread walks epochs in order).
struct EpochCache {
    epoch: u64,
    perm: Vec<u32>,
}

impl EpochCache {
    fn get(&mut self, stream: &Stream, p: u64) -> usize {
        let epoch = p / stream.len as u64;
        if epoch != self.epoch || self.perm.is_empty() {
            self.perm = stream.permutation(epoch);
            self.epoch = epoch;
        }
        self.perm[(p % stream.len as u64) as usize] as usize
    }
}

/// What the producer thread draws from.
enum Plan {
    Synthetic {
        shapes: Vec<Shape>,
        seed: u64,
    },
    Indexed {
        index: Arc<dyn Index>,
        stream: Stream,
    },
    Mixed {
        real: Arc<dyn Index>,
        real_stream: Stream,
        synth: Arc<dyn Index>,
        synth_stream: Stream,
        real_fraction: f64,
        seed: u64,
    },
}

/// An endless, deterministic stream of training batches. See the module docs.
pub struct Loader {
    receiver: Option<Receiver<Result<Batch, DataError>>>,
    worker: Option<JoinHandle<()>>,
    /// Number of examples in the source's index (`None` for synthetic).
    len: Option<usize>,
}

fn build_plan(source: &DataSource, config: &LoaderConfig) -> Result<Plan, DataError> {
    let shuffle = config.shuffle_buffer > 0;
    let stream = |len: usize, salt: u64| Stream { len, seed: config.seed ^ salt, shuffle };
    let nonempty = |n: usize, what: &str| {
        if n == 0 {
            Err(DataError::Config(format!("{what} has no examples for the requested selection")))
        } else {
            Ok(())
        }
    };
    if let Some(label) = config.label_repeats.iter().position(|&r| r == 0) {
        return Err(DataError::Config(format!(
            "label_repeats[{label}] is 0: leave the shape or class out of the selection instead"
        )));
    }
    if let Some(label) = config.label_repeats.iter().position(|&r| r > MAX_LABEL_REPEAT) {
        return Err(DataError::Config(format!(
            "label_repeats[{label}] is {}, above the limit of {MAX_LABEL_REPEAT} (the index holds every repeat)",
            config.label_repeats[label]
        )));
    }
    let repeated = |index: Arc<dyn Index>| Repeated::wrap(index, &config.label_repeats);
    Ok(match source {
        DataSource::Synthetic { shapes, seed } => {
            if shapes.is_empty() {
                return Err(DataError::Config("synthetic source has no shapes".into()));
            }
            // Rendering cycles through the shapes, so a shape repeated r times in the cycle
            // is drawn r times as often.
            let cycle = shapes
                .iter()
                .flat_map(|&s| std::iter::repeat_n(s, repeat_of(&config.label_repeats, s.label()) as usize))
                .collect();
            Plan::Synthetic { shapes: cycle, seed: seed ^ config.seed.rotate_left(32) }
        }
        DataSource::Symsol { path, split, shapes } => {
            if shapes.is_empty() {
                return Err(DataError::Config("SYMSOL source has no shapes".into()));
            }
            let index: Arc<dyn Index> = if symsol::find_tfds_dir(path).is_some() {
                Arc::new(TfdsIndex::build(path, *split, shapes)?)
            } else {
                Arc::new(RawIndex::build(path, *split, shapes)?)
            };
            nonempty(index.len(), &path.display().to_string())?;
            let index = repeated(index);
            let stream = stream(index.len(), 0);
            Plan::Indexed { index, stream }
        }
        DataSource::Pascal3d { path, split, classes, synthetic, real_fraction } => {
            let real = PascalIndex { items: pascal3d::annotations(path, *split, classes)? };
            nonempty(real.len(), &path.display().to_string())?;
            let real = repeated(Arc::new(real));
            let real_stream = stream(real.len(), 0);
            match synthetic {
                None => Plan::Indexed { index: real, stream: real_stream },
                Some(dir) => {
                    if !(0.0..=1.0).contains(real_fraction) {
                        return Err(DataError::Config(format!("real_fraction {real_fraction} is not in [0, 1]")));
                    }
                    let synth = repeated(Arc::new(SyntheticIndex { items: pascal3d::synthetic_images(dir, classes)? }));
                    let synth_stream = stream(synth.len(), 0x5EED_5EED);
                    Plan::Mixed {
                        real,
                        real_stream,
                        synth,
                        synth_stream,
                        real_fraction: f64::from(*real_fraction),
                        seed: config.seed,
                    }
                }
            }
        }
        DataSource::Folder { path, .. } | DataSource::Bop { path, .. } => {
            let (items, all) = object_instances(source)?.expect("a folder or BOP source");
            let index = ObjectsIndex::new(items, &all, path)?;
            nonempty(index.len(), &path.display().to_string())?;
            let index = repeated(Arc::new(index));
            let stream = stream(index.len(), 0);
            Plan::Indexed { index, stream }
        }
    })
}

/// Writes an RGB image into `out` as three planes (`[3, H, W]`, the layout of
/// [`Batch::images`]) with values in `[0, 1]`.
///
/// # Panics
/// If `out.len() != 3·width·height`.
pub fn write_planar(image: &image::RgbImage, out: &mut [f32]) {
    let plane = image.width() as usize * image.height() as usize;
    assert_eq!(out.len(), 3 * plane, "planar buffer must hold 3·H·W values");
    let (r, rest) = out.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    for (k, px) in image.as_raw().chunks_exact(3).enumerate() {
        r[k] = f32::from(px[0]) / 255.0;
        g[k] = f32::from(px[1]) / 255.0;
        b[k] = f32::from(px[2]) / 255.0;
    }
}

fn to_batch(items: Vec<Item>, size: usize) -> Batch {
    let n = items.len();
    let plane = size * size;
    let mut images = vec![0f32; n * 3 * plane];
    let mut rotations = Vec::with_capacity(n);
    let mut labels = Vec::with_capacity(n);
    for (b, (img, rot, label)) in items.into_iter().enumerate() {
        let base = b * 3 * plane;
        write_planar(&img, &mut images[base..base + 3 * plane]);
        rotations.push(rot);
        labels.push(label);
    }
    Batch { images, batch_size: n, height: size, width: size, rotations, labels }
}

/// Loads batch `k` (the producer's per-batch work, on the worker pool).
struct Producer {
    plan: Plan,
    config: LoaderConfig,
    caches: [EpochCache; 2],
}

impl Producer {
    fn batch(&mut self, k: u64) -> Result<Batch, DataError> {
        let b = self.config.batch_size as u64;
        let size = self.config.image_size as u32;
        let positions: Vec<u64> = (k * b..(k + 1) * b).collect();
        // Resolve positions to index entries first (cheap, sequential), then load in parallel.
        let items: Vec<Item> = match &self.plan {
            Plan::Synthetic { shapes, seed } => {
                let (shapes, seed) = (shapes.clone(), *seed);
                positions
                    .par_iter()
                    .map(|&p| {
                        let shape = shapes[(p % shapes.len() as u64) as usize];
                        let ex = crate::render::synthetic_example(shape, seed, p, size);
                        Ok((resize(ex.image, size), so3_grid::to_row_major_f32(&ex.rotation), shape.label()))
                    })
                    .collect::<Result<_, DataError>>()?
            }
            Plan::Indexed { index, stream } => {
                let picks: Vec<usize> = positions.iter().map(|&p| self.caches[0].get(stream, p)).collect();
                picks.par_iter().map(|&i| index.load(i, size)).collect::<Result<_, _>>()?
            }
            Plan::Mixed { real, real_stream, synth, synth_stream, real_fraction, seed } => {
                let picks: Vec<(bool, usize)> = positions
                    .iter()
                    .map(|&p| {
                        let mut coin = ChaCha8Rng::seed_from_u64(*seed ^ 0xC014_C014);
                        coin.set_stream(p);
                        if coin.random::<f64>() < *real_fraction {
                            (true, self.caches[0].get(real_stream, p))
                        } else {
                            (false, self.caches[1].get(synth_stream, p))
                        }
                    })
                    .collect();
                picks
                    .par_iter()
                    .map(|&(is_real, i)| if is_real { real.load(i, size) } else { synth.load(i, size) })
                    .collect::<Result<_, _>>()?
            }
        };
        let (turn, mirror) = (self.config.in_plane_rotation, self.config.mirror);
        let items = if turn == InPlaneRotation::None && mirror == Mirror::None {
            items
        } else {
            let seed = self.config.seed;
            items
                .into_par_iter()
                .zip(positions)
                .map(|((img, rot, label), p)| {
                    // Mirrors are SYMSOL-only (checked when the loader is built), so the label
                    // names the solid whose own mirror the label takes.
                    let line = mirror
                        .line_angle()
                        .filter(|_| mirror.flips(seed, p))
                        .and_then(|l| Shape::from_label(label.into()).map(|s| (l, s)));
                    let (img, rot) = augment::mirror_and_roll(&img, &rot, line, turn.angle(seed, p));
                    (img, rot, label)
                })
                .collect()
        };
        Ok(to_batch(items, self.config.image_size))
    }
}

/// Refuses mirrors of images that HyperPose did not render. A mirrored label takes the
/// solid's own mirror symmetry in the renderer's object frame, with the renderer's marks
/// (cylO's dot, sphereX's dot), and `mirror = "light"` the renderer's light direction; the
/// published SYMSOL renders need share neither, so there a mirrored label could be turned.
fn check_mirror_source(source: &DataSource, mirror: Mirror) -> Result<(), DataError> {
    let path = match source {
        DataSource::Synthetic { .. } => return Ok(()),
        DataSource::Symsol { path, .. } => path,
        _ => {
            return Err(DataError::Config(format!(
                "mirror = \"{}\" applies to SYMSOL data only: mirroring a {} image needs each object's own mirror \
                 symmetry, which the dataset does not give",
                mirror.name(),
                source.kind()
            )))
        }
    };
    // No TFDS folder at all (a raw layout) is not ours either; a broken one is its reader's error.
    let ours = symsol::find_tfds_dir(path).is_some() && symsol::TfdsDir::open(path)?.written_by_hyperpose();
    if ours {
        return Ok(());
    }
    Err(DataError::Config(format!(
        "mirror = \"{}\" needs HyperPose's own SYMSOL renders, and {} is not one (no dataset_info.json naming \
         HyperPose as its writer): a mirrored label uses the solids' mirror symmetries, marks and light of \
         HyperPose's renderer, which other renders need not share. Train on it with mirror = \"none\"",
        mirror.name(),
        path.display()
    )))
}

impl Loader {
    /// Index `source` and start the background producer at `config.start_batch`.
    pub fn new(source: DataSource, config: LoaderConfig) -> Result<Loader, DataError> {
        if config.batch_size == 0 {
            return Err(DataError::Config("batch_size must be positive".into()));
        }
        if config.image_size == 0 || config.image_size > 8192 {
            return Err(DataError::Config(format!("image_size {} is not in 1..=8192", config.image_size)));
        }
        if config.mirror != Mirror::None {
            check_mirror_source(&source, config.mirror)?;
        }
        let plan = build_plan(&source, &config)?;
        let len = match &plan {
            Plan::Synthetic { .. } => None,
            Plan::Indexed { index, .. } => Some(index.len()),
            Plan::Mixed { real, synth, .. } => Some(real.len() + synth.len()),
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(config.workers)
            .thread_name(|i| format!("hyperpose-loader-{i}"))
            .build()
            .map_err(|e| DataError::Config(format!("cannot start loader threads: {e}")))?;
        // Two batches in flight: enough to hide decoding behind a training step.
        let (tx, rx) = sync_channel(2);
        let start = config.start_batch;
        let empty = || EpochCache { epoch: u64::MAX, perm: Vec::new() };
        let mut producer = Producer { plan, config, caches: [empty(), empty()] };
        let worker = std::thread::Builder::new()
            .name("hyperpose-loader".into())
            .spawn(move || {
                pool.install(|| {
                    for k in start.. {
                        let batch = producer.batch(k);
                        let failed = batch.is_err();
                        if tx.send(batch).is_err() || failed {
                            break;
                        }
                    }
                })
            })
            .map_err(|e| DataError::Config(format!("cannot start loader thread: {e}")))?;
        Ok(Loader { receiver: Some(rx), worker: Some(worker), len })
    }

    /// Number of indexed examples (one epoch), or `None` for the synthetic source.
    pub fn epoch_len(&self) -> Option<usize> {
        self.len
    }
}

/// Endless: yields batch `start_batch`, `start_batch + 1`, …; after an error (an unreadable
/// record or image) the stream ends.
impl Iterator for Loader {
    type Item = Result<Batch, DataError>;

    fn next(&mut self) -> Option<Self::Item> {
        self.receiver.as_ref()?.recv().ok()
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        // Closing the channel makes the producer's next send fail, ending its loop.
        self.receiver = None;
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

/// One pass over the examples of `source` in file order, for evaluation.
///
/// Only SYMSOL sources have [`Example`]s (a shape and its equivalent rotations); for Pascal3D+
/// use [`pascal3d::annotations`] and [`pascal3d::load_crop`]; a synthetic source has no fixed
/// examples (render a test split with `hyperpose render` instead).
pub fn open_examples(
    source: &DataSource,
) -> Result<Box<dyn Iterator<Item = Result<Example, DataError>> + Send>, DataError> {
    match source {
        DataSource::Symsol { path, split, shapes } => symsol::examples(path, *split, shapes),
        DataSource::Synthetic { .. } => Err(DataError::Config(
            "a synthetic source has no fixed examples; write a test split with `hyperpose render` and read that".into(),
        )),
        DataSource::Pascal3d { .. } | DataSource::Folder { .. } | DataSource::Bop { .. } => Err(DataError::Config(
            format!("{} objects are not SYMSOL examples; use open_samples, which reads every source", source.kind()),
        )),
    }
}

/// One evaluation item of any source: the image as the model sees it, the rotation and its
/// equivalents, and where it came from. What `eval`, `data list` and the Python package read.
#[derive(Debug, Clone)]
pub struct Sample {
    /// The class, shape or object name (the report's column).
    pub class: String,
    /// The image as the model sees it: a boxed object cropped as training crops it, a SYMSOL
    /// image as stored; `size`×`size` when [`open_samples`] was given a size.
    pub image: RgbImage,
    /// The annotated rotation (object to camera).
    pub rotation: nalgebra::Rotation3<f64>,
    /// Every equivalent rotation, `rotation` first.
    pub equivalent: Vec<nalgebra::Rotation3<f64>>,
    /// The image file, for sources with one file per image.
    pub image_path: Option<PathBuf>,
    /// The object's box in pixel edges (`[x0, y0, x1, y1]`), for boxed sources.
    pub bbox: Option<[f64; 4]>,
}

/// The examples of `source` for evaluation, in file order, with how many there are when the
/// source knows it without reading images. Boxed objects (Pascal3D+, folder, BOP) are cropped
/// and resized to `size` exactly as the training loader does; SYMSOL images are resized to
/// `size` when it is given. Pascal3D+'s test split is the common protocol's (VOC val, easy
/// objects only; [`pascal3d::annotations`]).
pub fn open_samples(source: &DataSource, size: Option<u32>) -> Result<(SampleIter, Option<usize>), DataError> {
    let fit = move |img: RgbImage| match size {
        Some(s) => resize(img, s),
        None => img,
    };
    match source {
        DataSource::Symsol { .. } | DataSource::Synthetic { .. } => {
            let it = open_examples(source)?.map(move |r| {
                r.map(|ex| Sample {
                    class: ex.shape.name().to_string(),
                    image: fit(ex.image),
                    rotation: ex.rotation,
                    equivalent: ex.equivalent,
                    image_path: None,
                    bbox: None,
                })
            });
            Ok((Box::new(it), None))
        }
        DataSource::Pascal3d { path, split, classes, .. } => {
            let anns = pascal3d::annotations(path, *split, classes)?;
            let n = anns.len();
            let it = anns.into_iter().map(move |a| {
                let b = a.object.bbox;
                let image = match size {
                    Some(s) => pascal3d::load_crop(&a, s)?,
                    // As annotated: Pascal3D+'s boxes refer to the stored pixels.
                    None => pascal3d::load_stored_image(&a.image)?,
                };
                Ok(Sample {
                    class: a.class,
                    image,
                    rotation: a.rotation,
                    equivalent: vec![a.rotation],
                    image_path: Some(a.image),
                    bbox: Some([b[0] - 1.0, b[1] - 1.0, b[2], b[3]]),
                })
            });
            Ok((Box::new(it), Some(n)))
        }
        DataSource::Folder { .. } | DataSource::Bop { .. } => {
            let (items, _) = object_instances(source)?.expect("a folder or BOP source");
            let n = items.len();
            let it = items.into_iter().map(move |inst| {
                let image = match size {
                    Some(s) => inst.load(s)?,
                    None => pascal3d::load_image(&inst.image)?,
                };
                let equivalent = inst.equivalent();
                Ok(Sample {
                    class: inst.object,
                    image,
                    rotation: inst.rotation,
                    equivalent,
                    image_path: Some(inst.image),
                    bbox: inst.bbox,
                })
            });
            Ok((Box::new(it), Some(n)))
        }
    }
}

/// What [`open_samples`] yields.
pub type SampleIter = Box<dyn Iterator<Item = Result<Sample, DataError>> + Send>;
