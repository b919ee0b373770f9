//! An append-only journal of finished work, one JSON line per item, so that a run that is
//! killed loses nothing: `dpvl eval --resume` reads back the images an earlier run scored and
//! runs only the rest (the evaluation of Sec. 4.2 over hundreds of images takes tens of minutes
//! on a CPU, and its CSV is only written at the end).
//!
//! The first line records the run's settings; a journal is only resumed by a run with the same
//! ones, since a record made with other weights or options would mix two evaluations in one
//! table. A kill can cut the last line short: that line is dropped (and cut from the file
//! before anything is appended), while a bad line before the end is a corrupt journal and an
//! error.

use anyhow::{bail, Context, Result};
use serde::{de::DeserializeOwned, Serialize};
use serde_json::Value;
use std::fs::{File, OpenOptions};
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The header line's key, which also tells a journal from another JSON-lines file.
const FORMAT_KEY: &str = "dpvl_journal";
const FORMAT_VERSION: u64 = 1;

/// An open journal, appending.
#[derive(Debug)]
pub struct Journal {
    file: File,
    path: PathBuf,
}

impl Journal {
    /// A new journal at `path` for a run with `settings`, replacing any file there.
    pub fn create(path: &Path, settings: &Value) -> Result<Journal> {
        let file =
            File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        let mut journal = Journal {
            file,
            path: path.to_owned(),
        };
        journal.append(&serde_json::json!({ FORMAT_KEY: FORMAT_VERSION, "settings": settings }))?;
        Ok(journal)
    }

    /// Whether the journal at `path` has a whole header written with `settings`: one that
    /// [`Journal::resume`] would not refuse for its settings.
    pub fn written_with(path: &Path, settings: &Value) -> bool {
        let Ok(bytes) = std::fs::read(path) else {
            return false;
        };
        let Some(line) = bytes.split_inclusive(|b| *b == b'\n').next() else {
            return false;
        };
        std::str::from_utf8(line)
            .is_ok_and(|line| header_differs(line, settings).is_ok_and(|d| d.is_empty()))
    }

    /// The records of the journal at `path`, and the journal open to append more. Fails when
    /// the file is not a journal, is corrupt before its last line, or was written with other
    /// settings (naming the ones that differ); the file is then left as it was.
    pub fn resume<T: DeserializeOwned>(path: &Path, settings: &Value) -> Result<(Journal, Vec<T>)> {
        // Bytes, not a string: a kill can cut a line inside a multi-byte character.
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        let mut records = vec![];
        let mut kept = 0;
        for (n, line) in bytes.split_inclusive(|b| *b == b'\n').enumerate() {
            let complete = line.ends_with(b"\n");
            let corrupt = |why: String| {
                anyhow::anyhow!(
                    "{} line {}: {why}; it is not a journal dpvl can resume (remove it to start over)",
                    path.display(),
                    n + 1
                )
            };
            let line = match std::str::from_utf8(line) {
                Ok(line) => line,
                Err(_) if !complete && n > 0 => break,
                Err(e) => return Err(corrupt(format!("not UTF-8 ({e})"))),
            };
            if n == 0 {
                let differ = header_differs(line, settings).map_err(corrupt)?;
                if !differ.is_empty() {
                    bail!(
                        "{} was written by a run with other settings ({}); remove it to start over, or choose another --out",
                        path.display(),
                        differ.join(", ")
                    );
                }
            } else {
                match serde_json::from_str::<T>(line) {
                    Ok(r) => records.push(r),
                    // A kill cut it short: the work it recorded is simply done again.
                    Err(_) if !complete => break,
                    Err(e) => return Err(corrupt(e.to_string())),
                }
            }
            // Whole, even if its newline is missing (added below).
            kept += line.len();
        }
        if kept == 0 {
            bail!("{} is empty: not a journal dpvl can resume", path.display());
        }
        let mut file = OpenOptions::new()
            .write(true)
            .open(path)
            .with_context(|| format!("cannot write {}", path.display()))?;
        let write = |e: std::io::Error| anyhow::anyhow!("cannot write {}: {e}", path.display());
        file.set_len(kept as u64).map_err(write)?;
        file.seek(SeekFrom::End(0)).map_err(write)?;
        if !bytes[..kept].ends_with(b"\n") {
            file.write_all(b"\n").map_err(write)?;
        }
        Ok((
            Journal {
                file,
                path: path.to_owned(),
            },
            records,
        ))
    }

    /// Appends one record as one write, so that a kill leaves it whole or cut short, never
    /// mixed with the next.
    pub fn append<T: Serialize>(&mut self, record: &T) -> Result<()> {
        let mut line = serde_json::to_string(record)?;
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .with_context(|| format!("cannot write {}", self.path.display()))
    }
}

/// The settings that a journal's first line records otherwise than `settings`, or why the line
/// is no journal header (of this version). One reading for [`Journal::resume`] and
/// [`Journal::written_with`], so that the question a runner asks first is the one resume
/// answers.
fn header_differs(line: &str, settings: &Value) -> Result<Vec<String>, String> {
    let header: Value =
        serde_json::from_str(line).map_err(|e| format!("not a journal header ({e})"))?;
    if header[FORMAT_KEY] != FORMAT_VERSION {
        return Err(format!("not a journal header of version {FORMAT_VERSION}"));
    }
    Ok(differing_keys(&header["settings"], settings))
}

/// The top-level keys whose values differ between two settings objects (all of them, sorted).
fn differing_keys(old: &Value, new: &Value) -> Vec<String> {
    let (empty_old, empty_new) = (Default::default(), Default::default());
    let old = old.as_object().unwrap_or(&empty_old);
    let new = new.as_object().unwrap_or(&empty_new);
    let mut keys: Vec<String> = old
        .keys()
        .chain(new.keys())
        .filter(|k| old.get(*k) != new.get(*k))
        .cloned()
        .collect();
    keys.sort();
    keys.dedup();
    keys
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("dpvl-journal-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir.join("progress.jsonl")
    }

    #[test]
    fn a_journal_cut_short_by_a_kill_gives_back_its_whole_records_and_goes_on() {
        let path = tmp("torn");
        let settings = json!({"checkpoint": "ape", "pnp": "plain"});
        let mut j = Journal::create(&path, &settings).unwrap();
        for k in 0..3u32 {
            j.append(&json!({"image": k, "error": 0.1 + k as f64}))
                .unwrap();
        }
        drop(j);
        // A kill in the middle of the fourth record's write.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(b"{\"image\": 3, \"err").unwrap();
        drop(f);
        let (mut j, back) = Journal::resume::<Value>(&path, &settings).unwrap();
        assert_eq!(back.len(), 3);
        assert_eq!(back[2], json!({"image": 2, "error": 2.1}));
        j.append(&json!({"image": 3, "error": 3.1})).unwrap();
        drop(j);
        let (_, back) = Journal::resume::<Value>(&path, &settings).unwrap();
        let images: Vec<u64> = back.iter().map(|r| r["image"].as_u64().unwrap()).collect();
        assert_eq!(
            images,
            [0, 1, 2, 3],
            "the torn line must be gone, not glued to the next"
        );
        // A record whole but for its newline is kept, and the next starts on a line of its own.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(b"{\"image\": 4, \"error\": 4.1}").unwrap();
        drop(f);
        let (mut j, back) = Journal::resume::<Value>(&path, &settings).unwrap();
        assert_eq!(back.len(), 5);
        j.append(&json!({"image": 5, "error": 5.1})).unwrap();
        drop(j);
        assert_eq!(
            Journal::resume::<Value>(&path, &settings).unwrap().1.len(),
            6
        );
        // Cut inside a multi-byte character (a path in an error message, say): still torn.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(&"{\"image\": 6, \"why\": \"caf\u{e9}".as_bytes()[..25])
            .unwrap();
        drop(f);
        assert_eq!(
            Journal::resume::<Value>(&path, &settings).unwrap().1.len(),
            6
        );
        std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
    }

    #[test]
    fn a_journal_of_other_settings_or_corrupt_inside_is_refused_and_kept() {
        let path = tmp("refused");
        let settings = json!({"checkpoint": "ape", "pnp": "plain", "overlays": 12});
        let mut j = Journal::create(&path, &settings).unwrap();
        j.append(&json!({"image": 0})).unwrap();
        drop(j);
        let before = std::fs::read_to_string(&path).unwrap();
        let other = json!({"checkpoint": "driller", "pnp": "plain", "max_images": 3});
        let e = Journal::resume::<Value>(&path, &other)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("other settings (checkpoint, max_images, overlays)"),
            "{e}"
        );
        assert_eq!(std::fs::read_to_string(&path).unwrap(), before);
        // What a runner that owns the folder asks before resuming.
        assert!(Journal::written_with(&path, &settings));
        assert!(!Journal::written_with(&path, &other));
        // A header cut inside its JSON is torn; one cut at its newline is whole, and resume
        // takes it (adding the newline), so it counts as written with these settings.
        let header_end = before.find('\n').unwrap();
        std::fs::write(&path, &before[..header_end - 3]).unwrap();
        assert!(!Journal::written_with(&path, &settings), "a torn header");
        std::fs::write(&path, &before[..header_end]).unwrap();
        assert!(Journal::written_with(&path, &settings));
        assert!(Journal::resume::<Value>(&path, &settings).is_ok());
        assert!(!Journal::written_with(
            &path.with_extension("absent"),
            &settings
        ));
        std::fs::write(&path, &before).unwrap();
        // A bad line that is not the last is not a kill's doing.
        std::fs::write(&path, format!("{before}garbage\n{{\"image\": 1}}\n")).unwrap();
        let e = Journal::resume::<Value>(&path, &settings)
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 3"), "{e}");
        // Nor is a file that never was a journal, or an empty one.
        std::fs::write(&path, "scene_id,im_id\n").unwrap();
        let e = Journal::resume::<Value>(&path, &settings)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a journal header"), "{e}");
        std::fs::write(&path, "").unwrap();
        let e = Journal::resume::<Value>(&path, &settings)
            .unwrap_err()
            .to_string();
        assert!(e.contains("is empty"), "{e}");
        std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
    }
}
