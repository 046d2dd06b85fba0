//! Uploaded images: the Content-Type, the format sniffed from the bytes, the header's
//! dimensions against the pixel limit before any decoding, then the decode `hyperpose predict`
//! does on a file (so the pixels, and the numbers, are the same).

use axum::http::{header, HeaderMap, StatusCode};
use hyperpose_data::{DataError, Location};

use crate::error::ApiError;

/// The Content-Types an image body may carry (none at all is taken as octet-stream).
pub const IMAGE_TYPES: [&str; 3] = ["image/png", "image/jpeg", "application/octet-stream"];

/// Refuses (415) a body whose Content-Type is not one of [`IMAGE_TYPES`].
pub fn check_image_content_type(headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(value) = headers.get(header::CONTENT_TYPE) else { return Ok(()) };
    let text = value.to_str().unwrap_or("");
    let essence = text.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
    if IMAGE_TYPES.contains(&essence.as_str()) {
        Ok(())
    } else {
        Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            format!("Content-Type '{text}' is not an image: send the PNG or JPEG bytes as image/png, image/jpeg or application/octet-stream"),
        ))
    }
}

/// Decodes a PNG or JPEG upload to RGB: 415 for anything else, 413 when its header claims more
/// than `max_pixels` pixels (checked before decoding), 400 when it is truncated or corrupt.
pub fn decode_upload(bytes: &[u8], max_pixels: u64) -> Result<image::RgbImage, ApiError> {
    if bytes.is_empty() {
        return Err(ApiError::bad_request("the request body is empty: send a PNG or JPEG image"));
    }
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| ApiError::bad_request(format!("cannot read the image: {e}")))?;
    match reader.format() {
        Some(image::ImageFormat::Png | image::ImageFormat::Jpeg) => {}
        Some(other) => {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                format!("the body is a {other:?} image: only PNG and JPEG are accepted"),
            ))
        }
        None => {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                format!("the body ({} bytes) is not a PNG or JPEG image", bytes.len()),
            ))
        }
    }
    // Only the header is read here, so no allocation limit applies yet; the decode below has
    // the image crate's default one.
    let mut reader = reader;
    reader.no_limits();
    let (w, h) = reader.into_dimensions().map_err(|e| corrupt(&e.to_string()))?;
    let pixels = u64::from(w) * u64::from(h);
    if pixels > max_pixels {
        return Err(ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!("the image is {w}×{h} = {pixels} pixels, more than the limit of {max_pixels} (--max-pixels)"),
        ));
    }
    if pixels == 0 {
        return Err(ApiError::bad_request(format!("the image is empty ({w}×{h})")));
    }
    hyperpose_data::symsol::decode_image(bytes, &Location::file("upload")).map_err(|e| match e {
        DataError::Image { detail, .. } => corrupt(&detail),
        other => corrupt(&other.to_string()),
    })
}

/// 400 for an image the decoder gave up on.
fn corrupt(detail: &str) -> ApiError {
    ApiError::bad_request(format!("the image is truncated or corrupt: {detail}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32) -> Vec<u8> {
        let mut out = Vec::new();
        image::RgbImage::from_pixel(w, h, image::Rgb([1, 2, 3]))
            .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    /// A PNG chunk with its CRC.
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

    #[test]
    fn a_huge_header_is_refused_before_decoding() {
        let mut ihdr = 30000u32.to_be_bytes().to_vec();
        ihdr.extend_from_slice(&30000u32.to_be_bytes());
        ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
        let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
        png.extend(chunk(b"IHDR", &ihdr));
        png.extend(chunk(b"IDAT", &[0x78, 0x9c, 0x03, 0x00]));
        png.extend(chunk(b"IEND", &[]));
        let e = decode_upload(&png, 40_000_000).unwrap_err();
        assert_eq!(e.status, StatusCode::PAYLOAD_TOO_LARGE, "{e}");
        assert!(e.message.contains("30000×30000"), "{e}");
    }

    #[test]
    fn statuses_say_what_is_wrong() {
        let ok = png(20, 10);
        assert_eq!(decode_upload(&ok, 1000).unwrap().dimensions(), (20, 10));
        let e = decode_upload(&ok, 100).unwrap_err();
        assert_eq!(e.status, StatusCode::PAYLOAD_TOO_LARGE);
        assert!(e.message.contains("20×10"), "{e}");
        let e = decode_upload(b"hello, this is text", 1000).unwrap_err();
        assert_eq!(e.status, StatusCode::UNSUPPORTED_MEDIA_TYPE, "{e}");
        let e = decode_upload(&ok[..ok.len() - 20], 1000).unwrap_err();
        assert_eq!(e.status, StatusCode::BAD_REQUEST);
        assert!(e.message.contains("truncated or corrupt"), "{e}");
        assert_eq!(decode_upload(b"", 10).unwrap_err().status, StatusCode::BAD_REQUEST);
        let mut h = HeaderMap::new();
        assert!(check_image_content_type(&h).is_ok());
        h.insert(header::CONTENT_TYPE, "image/PNG".parse().unwrap());
        assert!(check_image_content_type(&h).is_ok());
        h.insert(header::CONTENT_TYPE, "text/plain".parse().unwrap());
        assert_eq!(check_image_content_type(&h).unwrap_err().status, StatusCode::UNSUPPORTED_MEDIA_TYPE);
    }
}
