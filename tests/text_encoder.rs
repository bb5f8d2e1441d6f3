//! The shipped text encoder (models/text-encoder, f16 weights run in candle) against an
//! independent float64 numpy implementation of the same BERT from the package's f32 weights
//! (`lab/tools/minilm_reference.py`, recorded in `tests/data/minilm_reference.json`), and its
//! answers to text a person or a fuzzer might send.

use dreamfly_cloud::text::encoder::{EncoderError, TextEncoder};
use dreamfly_cloud::text::reader::{ReadError, TextReader};
use serde::Deserialize;
use std::path::Path;
use std::sync::Arc;

#[derive(Deserialize)]
struct Reference {
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    text: String,
    ids: Vec<u32>,
    hidden_first4: Vec<Vec<f32>>,
    embedding: Vec<f32>,
}

fn encoder() -> TextEncoder {
    TextEncoder::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("models/text-encoder")).unwrap()
}

fn reference() -> Reference {
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/minilm_reference.json");
    serde_json::from_slice(&std::fs::read(file).unwrap()).unwrap()
}

fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    dot / (norm(a) * norm(b))
}

#[test]
fn it_reads_as_the_reference_implementation_does() {
    let enc = encoder();
    let row = enc.feature_width();
    let mut sentences = Vec::new();
    for case in reference().cases {
        let pieces = case.ids.len() - 2;
        if pieces == 0 {
            assert!(matches!(enc.encode(&case.text), Err(EncoderError::Empty)), "{:?}", case.text);
            continue;
        }
        let got = enc.encode(&case.text).unwrap();
        assert_eq!(got.pieces(), pieces, "{:?}", case.text);
        // f16 weights against float64: hidden values of magnitude ~1 agree to a few hundredths.
        for (i, want) in case.hidden_first4[1..=pieces].iter().enumerate() {
            for (j, w) in want.iter().enumerate() {
                let g = got.features[i * row + j];
                assert!((g - w).abs() < 0.05, "{:?} piece {i} value {j}: {g} vs {w}", case.text);
            }
        }
        let c = cosine(&got.sentence, &case.embedding);
        assert!(c > 0.999, "{:?}: sentence embedding cosine {c}", case.text);
        sentences.push(got.sentence);
    }
    // A paraphrase is nearer than another instruction.
    assert!(cosine(&sentences[0], &sentences[1]) > cosine(&sentences[0], &sentences[2]) + 0.2);
}

/// Each piece's features: its hidden state (the context) and then its input word embedding
/// (the word itself): the same word in two sentences has one lexical half and two hidden ones.
#[test]
fn a_piece_brings_its_context_and_its_word() {
    let enc = encoder();
    let (w, row) = (enc.width(), enc.feature_width());
    assert_eq!(row, 2 * w);
    let a = enc.encode("fly left now").unwrap();
    let b = enc.encode("turn left quickly").unwrap();
    assert_eq!((a.pieces(), b.pieces(), a.features.len()), (3, 3, 3 * row));
    let piece = |e: &dreamfly_cloud::text::encoder::EncodedText, i: usize| e.features[i * row..(i + 1) * row].to_vec();
    let (left_a, left_b) = (piece(&a, 1), piece(&b, 1));
    assert_eq!(left_a[w..], left_b[w..], "one word, one lexical half");
    assert!(cosine(&left_a[..w], &left_b[..w]) < 0.999, "two contexts, two hidden halves");
    let twenty = enc.encode("twenty").unwrap();
    let thirty = enc.encode("thirty").unwrap();
    assert_ne!(twenty.features[w..], thirty.features[w..]);
}

#[test]
fn hostile_text_gets_a_clear_answer() {
    let reader = TextReader::encoder(Arc::new(encoder()), 4);
    assert!(matches!(reader.read(""), Err(ReadError::Empty)));
    assert!(matches!(reader.read(" \t\n "), Err(ReadError::Empty)));
    let long = "fly forward ".repeat(1000);
    let e = reader.read(&long).err().unwrap().to_string();
    assert!(e.contains("word pieces") && e.contains("at most"), "{e}");
    // Emoji and other scripts are read (as [UNK] or their own pieces), never a panic.
    for text in ["🚁🚁🚁", "飞到红色的塔", "Лети к башне", "\u{0}\u{7f}fly"] {
        let read = reader.read(text).unwrap();
        assert!(!read.ids.is_empty(), "{text:?}");
    }
    // The second read of an instruction is the cache's.
    reader.read("Land on the roof.").unwrap();
    reader.read("Land on the roof.").unwrap();
    let c = reader.counters();
    assert_eq!(c.hits, 1, "{c:?}");
}
