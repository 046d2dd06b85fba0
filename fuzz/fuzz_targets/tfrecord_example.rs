//! TFRecord framing and `tf.train.Example` decoding: any bytes give records or errors, never a
//! panic. The CRCs stop mutations from reaching the Example decoder through the framing, so the
//! input is also decoded directly and framed before being read back.
#![no_main]

use std::path::Path;

use hyperpose_data::example::TfExample;
use hyperpose_data::tfrecord::{frame, RecordReader};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let at = Path::new("fuzz.tfrecord");
    // The input as a shard.
    for record in RecordReader::new(data, at).take(64) {
        match record {
            Ok(bytes) => {
                let _ = TfExample::decode(&bytes);
            }
            Err(e) => {
                // Errors must name the file.
                assert!(e.to_string().contains("fuzz.tfrecord"), "{e}");
            }
        }
    }
    // The input as one record's payload: the framing must round-trip it exactly.
    let shard = frame(data);
    let mut reader = RecordReader::new(&shard[..], at);
    assert_eq!(reader.next().expect("one record").expect("valid framing"), data);
    assert!(reader.next().is_none());
    // Decoded Examples re-encode to something that decodes to the same Example.
    if let Ok(ex) = TfExample::decode(data) {
        // Compared as bytes: a float feature may hold NaN, which is never equal to itself.
        let again = TfExample::decode(&ex.encode()).expect("re-encoded Example decodes");
        assert_eq!(again.encode(), ex.encode());
        for key in ["image", "label_shape", "rotations_equivalent"] {
            let _ = ex.bytes(key);
            let _ = ex.floats(key);
            let _ = ex.int64s(key);
        }
    }
});
