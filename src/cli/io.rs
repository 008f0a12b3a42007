//! Reading the corpus and writing outputs: atomically, so a failed run leaves nothing
//! half-written.

use std::fs::File;
use std::io::{self, BufRead, BufReader, BufWriter, IsTerminal, Write};
use std::path::Path;

use anyhow::{Context, Result};

use urvc::model::{read_jsonl, Episode, ReadError};

use super::BadInput;

/// The episodes of a JSON Lines file (or stdin), held at `vectors`.
pub fn load(path: &Path, vectors: urvc::vectors::Precision) -> Result<Vec<Episode>> {
    let reader: Box<dyn BufRead> = if path == Path::new("-") {
        if io::stdin().is_terminal() {
            eprintln!("urvc: reading episodes from stdin…");
        }
        Box::new(BufReader::new(io::stdin().lock()))
    } else {
        let f = File::open(path)
            .map_err(|e| BadInput(format!("cannot open --input {}: {e}", path.display())))?;
        Box::new(BufReader::with_capacity(1 << 20, f))
    };
    let episodes = read_jsonl(reader).map_err(|e| match e {
        ReadError::Input(e) => BadInput(format!("{}: {e}", path.display())),
        ReadError::Io(line, e) => BadInput(format!("{}: line {line}: {e}", path.display())),
    })?;
    if episodes.is_empty() {
        return Err(BadInput(format!("{}: no episodes in the input", path.display())).into());
    }
    Ok(episodes
        .into_iter()
        .map(|e| e.with_precision(vectors))
        .collect())
}

/// Writes to stdout (`-`) or atomically to a file: a temporary file renamed into place, so a
/// failed run never leaves a half-written output behind.
pub fn write_lines(path: &Path, body: impl FnOnce(&mut dyn Write) -> Result<()>) -> Result<()> {
    if path == Path::new("-") {
        let stdout = io::stdout();
        let mut w = BufWriter::new(stdout.lock());
        body(&mut w)?;
        return match w.flush() {
            Err(e) if e.kind() == io::ErrorKind::BrokenPipe => Ok(()),
            other => other.context("writing to stdout"),
        };
    }
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| BadInput(format!("--output {} is not a file path", path.display())))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let f = File::create(&tmp)
        .map_err(|e| BadInput(format!("cannot create --output {}: {e}", path.display())))?;
    let mut w = BufWriter::with_capacity(1 << 20, f);
    let written = body(&mut w).and_then(|()| {
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()?;
        Ok(())
    });
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.context(format!("writing {}", path.display())));
    }
    std::fs::rename(&tmp, path).with_context(|| format!("renaming into {}", path.display()))
}

/// Refuses an output directory that exists with something in it (an export never mixes its
/// files with others').
pub fn check_new_dir(out: &Path) -> Result<()> {
    if out.exists()
        && std::fs::read_dir(out)
            .map(|mut d| d.next().is_some())
            .unwrap_or(true)
    {
        return Err(BadInput(format!(
            "--output {} exists and is not empty; remove it or choose a new directory",
            out.display()
        ))
        .into());
    }
    Ok(())
}

/// Writes an export's files into a new directory `out`: built beside it, then renamed into
/// place, so a failed run leaves nothing half-written.
pub fn write_dir(out: &Path, files: &[(String, Vec<u8>)]) -> Result<()> {
    check_new_dir(out)?;
    let name = out.file_name().ok_or_else(|| {
        BadInput(format!(
            "--output {} is not a directory path",
            out.display()
        ))
    })?;
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let tmp = parent.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let written = (|| -> Result<()> {
        for (rel, bytes) in files {
            let path = tmp.join(rel);
            if let Some(p) = path.parent() {
                std::fs::create_dir_all(p).with_context(|| format!("creating {}", p.display()))?;
            }
            std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
        }
        if out.exists() {
            std::fs::remove_dir(out).with_context(|| format!("replacing {}", out.display()))?;
        }
        std::fs::rename(&tmp, out).with_context(|| format!("renaming into {}", out.display()))
    })();
    if written.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    written
}
