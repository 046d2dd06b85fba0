//! `symsol::decode_image`, which every reader uses, on images in the formats real datasets
//! hold: PNGs written here with the `image` crate's encoder (8- and 16-bit, grey, RGBA), and
//! JPEGs written by Pillow (`tests/fixtures/make_exif_jpeg.py`): EXIF orientations, progressive,
//! restart markers, greyscale, CMYK.

use std::io::Cursor;
use std::path::{Path, PathBuf};

use hyperpose_data::symsol::{decode_image, decode_image_as_stored};
use hyperpose_data::{DataError, Location};
use image::{ImageBuffer, ImageEncoder, Luma, LumaA, Rgb, Rgba};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

fn decode_fixture(name: &str) -> image::RgbImage {
    let path = fixture(name);
    let bytes = std::fs::read(&path).unwrap();
    decode_image(&bytes, &Location::file(&path)).unwrap_or_else(|e| panic!("{e}"))
}

fn png(width: u32, height: u32, color: image::ExtendedColorType, data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out).write_image(data, width, height, color).unwrap();
    out
}

fn decode(bytes: &[u8]) -> image::RgbImage {
    decode_image(bytes, &Location::file("test.png")).unwrap_or_else(|e| panic!("{e}"))
}

/// The colour at `(x, y)` is roughly `want` (JPEG is lossy).
fn near(img: &image::RgbImage, x: u32, y: u32, want: [u8; 3]) -> bool {
    let got = img.get_pixel(x, y).0;
    got.iter().zip(want).all(|(&g, w)| (i32::from(g) - i32::from(w)).abs() <= 40)
}

const RED: [u8; 3] = [255, 0, 0];
const BLUE: [u8; 3] = [0, 0, 255];
const GREY: [u8; 3] = [128, 128, 128];

/// Where the fixtures' red and blue blocks (stored top-left and top-right of a 24×16 image)
/// must be once the orientation is applied: (width, height, red corner, blue corner).
fn expected(orientation: u32) -> (u32, u32, (u32, u32), (u32, u32)) {
    match orientation {
        // As stored.
        1 => (24, 16, (1, 1), (22, 1)),
        // Turned 180°: top-left → bottom-right, top-right → bottom-left.
        3 => (24, 16, (22, 14), (1, 14)),
        // Turned 90° clockwise: top-left → top-right, top-right → bottom-right.
        6 => (16, 24, (14, 1), (14, 22)),
        // Turned 90° counter-clockwise: top-left → bottom-left, top-right → top-left.
        8 => (16, 24, (1, 22), (1, 1)),
        _ => unreachable!(),
    }
}

fn check_layout(name: &str, img: &image::RgbImage, orientation: u32) {
    let (w, h, red, blue) = expected(orientation);
    assert_eq!(img.dimensions(), (w, h), "{name}");
    assert!(near(img, red.0, red.1, RED), "{name}: red corner at {red:?}, got {:?}", img.get_pixel(red.0, red.1));
    assert!(
        near(img, blue.0, blue.1, BLUE),
        "{name}: blue corner at {blue:?}, got {:?}",
        img.get_pixel(blue.0, blue.1)
    );
    assert!(near(img, w / 2, h / 2, GREY), "{name}: grey centre");
    // And nothing red anywhere else that a wrong turn would put it.
    for (x, y) in [(1, 1), (w - 2, 1), (1, h - 2), (w - 2, h - 2)] {
        if (x, y) != red {
            assert!(!near(img, x, y, RED), "{name}: red at {:?} too", (x, y));
        }
    }
}

#[test]
fn exif_orientation_turns_photos_upright() {
    for o in [1, 3, 6, 8] {
        let name = format!("exif_orientation_{o}.jpg");
        check_layout(&name, &decode_fixture(&name), o);
    }
}

#[test]
fn as_stored_ignores_the_orientation() {
    for o in [1, 3, 6, 8] {
        let path = fixture(&format!("exif_orientation_{o}.jpg"));
        let img = decode_image_as_stored(&std::fs::read(&path).unwrap(), &Location::file(&path)).unwrap();
        check_layout(&format!("{} as stored", path.display()), &img, 1);
    }
}

#[test]
fn progressive_and_restart_marker_jpegs_decode() {
    // progressive.jpg also carries orientation 6.
    check_layout("progressive.jpg", &decode_fixture("progressive.jpg"), 6);
    check_layout("restart_markers.jpg", &decode_fixture("restart_markers.jpg"), 1);
}

#[test]
fn greyscale_and_cmyk_jpegs_become_rgb() {
    let grey = decode_fixture("grey.jpg");
    assert_eq!(grey.dimensions(), (24, 16));
    assert!(grey.pixels().all(|p| p[0] == p[1] && p[1] == p[2]), "grey stays grey in all three channels");
    // Red is darker than the mid-grey background in luma (0.299·255 ≈ 76), blue darker still.
    assert!(grey.get_pixel(1, 1)[0] < 100 && grey.get_pixel(22, 1)[0] < 60 && grey.get_pixel(12, 8)[0] > 110);
    let cmyk = decode_fixture("cmyk.jpg");
    check_layout("cmyk.jpg", &cmyk, 1);
}

#[test]
fn large_odd_sized_jpegs_decode() {
    // Sizes that are not multiples of the 16-pixel MCU, including a tall one.
    for (w, h) in [(1001, 701), (33, 517)] {
        let img = ImageBuffer::from_fn(w, h, |x, y| Rgb([(x % 256) as u8, (y % 256) as u8, 90]));
        let mut jpeg = Vec::new();
        img.write_to(&mut Cursor::new(&mut jpeg), image::ImageFormat::Jpeg).unwrap();
        let out = decode_image(&jpeg, &Location::file("big.jpg")).unwrap();
        assert_eq!(out.dimensions(), (w, h));
        let p = out.get_pixel(w - 1, h - 1).0;
        assert!((i32::from(p[2]) - 90).abs() < 12, "{p:?}");
    }
    // A greyscale JPEG from the `image` crate's encoder as well.
    let grey = ImageBuffer::from_fn(40, 30, |x, _| Luma([(x * 6) as u8]));
    let mut jpeg = Vec::new();
    grey.write_to(&mut Cursor::new(&mut jpeg), image::ImageFormat::Jpeg).unwrap();
    let out = decode_image(&jpeg, &Location::file("grey.jpg")).unwrap();
    assert_eq!(out.dimensions(), (40, 30));
    assert!(out.pixels().all(|p| p[0] == p[1] && p[1] == p[2]));
}

#[test]
fn eight_bit_pngs_rgb_and_grey() {
    let rgb: Vec<u8> = (0..6u8).flat_map(|i| [i * 40, 255 - i * 40, 7]).collect();
    let out = decode(&png(3, 2, image::ExtendedColorType::Rgb8, &rgb));
    assert_eq!(out.dimensions(), (3, 2));
    assert_eq!(out.as_raw(), &rgb, "8-bit RGB is exact");
    let grey = [0u8, 100, 200, 255];
    let out = decode(&png(2, 2, image::ExtendedColorType::L8, &grey));
    assert_eq!(out.as_raw(), &grey.iter().flat_map(|&g| [g, g, g]).collect::<Vec<u8>>());
}

#[test]
fn sixteen_bit_pngs_round_to_eight() {
    // (v + 128) / 257: 0 → 0, 128 → 0, 129 → 1, 32896 → 128, 65535 → 255, 65406 → 254.
    let values: [u16; 6] = [0, 128, 129, 32896, 65535, 65406];
    let want: Vec<u8> = values.iter().map(|&v| ((u32::from(v) + 128) / 257) as u8).collect();
    assert_eq!(want, [0, 0, 1, 128, 255, 254]);
    // Grey 16-bit: PNG stores samples big-endian; the encoder takes native-endian u16 bytes.
    let raw: Vec<u8> = values.iter().flat_map(|v| v.to_ne_bytes()).collect();
    let out = decode(&png(3, 2, image::ExtendedColorType::L16, &raw));
    assert_eq!(out.as_raw(), &want.iter().flat_map(|&g| [g, g, g]).collect::<Vec<u8>>());
    // RGB 16-bit: each channel rounded the same way.
    let rgb16: Vec<u16> = values.iter().flat_map(|&v| [v, 65535 - v, 32896]).collect();
    let raw: Vec<u8> = rgb16.iter().flat_map(|v| v.to_ne_bytes()).collect();
    let out = decode(&png(3, 2, image::ExtendedColorType::Rgb16, &raw));
    let want_rgb: Vec<u8> = rgb16.iter().map(|&v| ((u32::from(v) + 128) / 257) as u8).collect();
    assert_eq!(out.as_raw(), &want_rgb);
}

#[test]
fn alpha_is_composited_on_white() {
    // Opaque red, fully transparent red, half-transparent black, opaque blue.
    let px = [Rgba([255, 0, 0, 255]), Rgba([255, 0, 0, 0]), Rgba([0, 0, 0, 128]), Rgba([0, 0, 255, 255])];
    let img = ImageBuffer::from_fn(2, 2, |x, y| px[(y * 2 + x) as usize]);
    let out = decode(&png(2, 2, image::ExtendedColorType::Rgba8, img.as_raw()));
    assert_eq!(out.get_pixel(0, 0).0, [255, 0, 0]);
    assert_eq!(out.get_pixel(1, 0).0, [255, 255, 255], "transparent is white, not the hidden colour");
    // 255·(1 − 128/255) = 127.
    assert_eq!(out.get_pixel(0, 1).0, [127, 127, 127]);
    assert_eq!(out.get_pixel(1, 1).0, [0, 0, 255]);
    // 16-bit RGBA and grey+alpha (8 and 16 bit) too.
    let rgba16: Vec<u16> = vec![65535, 0, 0, 65535, 0, 0, 0, 0];
    let raw: Vec<u8> = rgba16.iter().flat_map(|v| v.to_ne_bytes()).collect();
    let out = decode(&png(2, 1, image::ExtendedColorType::Rgba16, &raw));
    assert_eq!(out.as_raw(), &[255, 0, 0, 255, 255, 255]);
    let la = ImageBuffer::from_fn(2, 1, |x, _| if x == 0 { LumaA([10u8, 255]) } else { LumaA([10, 0]) });
    let out = decode(&png(2, 1, image::ExtendedColorType::La8, la.as_raw()));
    assert_eq!(out.as_raw(), &[10, 10, 10, 255, 255, 255]);
    let la16: Vec<u8> = [2570u16, 65535, 0, 32768].iter().flat_map(|v| v.to_ne_bytes()).collect();
    let out = decode(&png(2, 1, image::ExtendedColorType::La16, &la16));
    // 65535·(1 − 32768/65535) = 32767 → (32767 + 128) / 257 = 127.
    assert_eq!(out.as_raw(), &[10, 10, 10, 127, 127, 127]);
}

#[test]
fn bad_images_are_one_line_errors_naming_the_file() {
    let mut truncated_png = png(4, 4, image::ExtendedColorType::Rgb8, &[9; 48]);
    truncated_png.truncate(truncated_png.len() / 2);
    let jpeg = std::fs::read(fixture("exif_orientation_6.jpg")).unwrap();
    let inputs: [(&str, Vec<u8>); 5] = [
        ("empty", Vec::new()),
        ("text", b"not an image\n\x1b[31mred\x1b[0m".to_vec()),
        ("truncated png", truncated_png),
        ("truncated jpeg", jpeg[..jpeg.len() / 2].to_vec()),
        ("jpeg header only", jpeg[..20].to_vec()),
    ];
    for (what, bytes) in inputs {
        let at = Location::record("shard-00001.tfrecord", 17);
        match decode_image(&bytes, &at) {
            Err(e @ DataError::Image { .. }) => {
                let msg = e.to_string();
                assert!(msg.starts_with("shard-00001.tfrecord: record 17: image does not decode"), "{what}: {msg}");
                assert!(!msg.contains('\n') && !msg.contains('\x1b'), "{what}: {msg:?}");
            }
            Err(e) => panic!("{what}: not an image error: {e}"),
            // A truncated baseline JPEG may still decode (the decoder fills what is missing);
            // it must then have the stored size.
            Ok(img) => assert!(what.starts_with("truncated jpeg") && img.dimensions() == (16, 24), "{what}"),
        }
    }
    // A PNG header claiming 100 000 × 100 000 RGB pixels (30 GB) is refused, not allocated.
    let mut huge = png(1, 1, image::ExtendedColorType::Rgb8, &[0, 0, 0]);
    huge[16..20].copy_from_slice(&100_000u32.to_be_bytes());
    huge[20..24].copy_from_slice(&100_000u32.to_be_bytes());
    let crc = crc32(&huge[12..29]);
    huge[29..33].copy_from_slice(&crc.to_be_bytes());
    let e = decode_image(&huge, &Location::file("huge.png")).unwrap_err().to_string();
    assert!(e.starts_with("huge.png: image does not decode") && !e.contains('\n'), "{e}");
}

/// The CRC-32 of PNG chunks (so the forged header above passes the decoder's check).
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xedb8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

/// A TIFF as the `image` crate's encoder (the `tiff` crate) writes it.
fn tiff(width: u32, height: u32, color: image::ExtendedColorType, data: &[u8]) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    image::codecs::tiff::TiffEncoder::new(&mut out).write_image(data, width, height, color).unwrap();
    out.into_inner()
}

#[test]
fn greyscale_tiffs_decode_as_itodd_stores_them() {
    // BOP's ITODD ships gray/{im_id:06}.tif, 8-bit greyscale.
    let grey: Vec<u8> = (0..6 * 4).map(|i| (i * 10) as u8).collect();
    let img = decode(&tiff(6, 4, image::ExtendedColorType::L8, &grey));
    assert_eq!(img.dimensions(), (6, 4));
    assert_eq!(img.get_pixel(5, 3).0, [230, 230, 230]);
    assert_eq!(img.get_pixel(1, 0).0, [10, 10, 10]);
    // 16-bit grey rounds to 8 bits as the PNG path does.
    let wide: Vec<u8> = [0u16, 257 * 7, 65535, 32896].iter().flat_map(|v| v.to_ne_bytes()).collect();
    let img = decode(&tiff(2, 2, image::ExtendedColorType::L16, &wide));
    assert_eq!([img.get_pixel(0, 0)[0], img.get_pixel(1, 0)[0], img.get_pixel(0, 1)[0]], [0, 7, 255]);
}
