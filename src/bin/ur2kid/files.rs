//! Reading and writing files: bounded reads, writes that never clobber an input, batch outputs,
//! the photos of a folder.

use std::path::{Path, PathBuf};

use serde::Serialize;
use ur2kid::{Error, Result};

pub fn read(path: &Path) -> Result<Vec<u8>> {
    ur2kid::image::read_file(path, ur2kid::image::MAX_FILE_BYTES)
}

/// Writes into a temporary file beside `path`, then renames it: a failing write (a full
/// disk, a missing folder, an interrupted run) leaves any file already at `path` as it was.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    // Through a symbolic link to the file it names, so that the link stays a link.
    let linked = std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_symlink());
    let resolved = if linked { path.canonicalize().ok() } else { None };
    let target = resolved.as_deref().unwrap_or(path);
    // A device or a pipe (/dev/stdout, /dev/full) is written as it is: a rename would replace it.
    if let Ok(meta) = std::fs::metadata(target)
        && !meta.is_file()
    {
        if meta.is_dir() {
            return Err(Error::write(path, std::io::Error::other("is a folder")));
        }
        return std::fs::OpenOptions::new()
            .write(true)
            .open(path)
            .and_then(|mut f| f.write_all(bytes))
            .map_err(|e| Error::write(path, e));
    }
    let name =
        path.file_name().ok_or_else(|| Error::InvalidArgument(format!("{}: not a file name", path.display())))?;
    let dir = target.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let tmp = dir.join(format!(".{}.{}.tmp", name.to_string_lossy(), std::process::id()));
    let written = std::fs::File::create(&tmp).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, target)
    });
    written.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::write(path, e)
    })
}

/// Refuses an output that is one of the inputs (`extract IMG IMG`).
pub fn check_output(output: &Path, inputs: &[&Path]) -> Result<()> {
    let Ok(out) = output.canonicalize() else { return Ok(()) };
    match inputs.iter().any(|i| i.canonicalize().is_ok_and(|i| i == out)) {
        true => Err(Error::InvalidArgument(format!("{} is an input; it would be overwritten", output.display()))),
        false => Ok(()),
    }
}

pub fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string(value).map_err(|e| Error::InvalidArgument(e.to_string()))?;
    write_file(path, text.as_bytes())
}

/// Names that announce a photo: such a file that cannot be decoded is a bad input, any other
/// file in an indexed folder is passed over with a note.
pub fn looks_like_photo(path: &Path) -> bool {
    const EXTENSIONS: &[&str] = &[
        "jpg", "jpeg", "jpe", "jfif", "png", "webp", "gif", "bmp", "pnm", "ppm", "pgm", "pbm", "tif", "tiff", "heic",
        "heif", "avif",
    ];
    path.extension().is_some_and(|e| EXTENSIONS.contains(&e.to_string_lossy().to_ascii_lowercase().as_str()))
}

/// Size and modification time: a file whose stamp is unchanged is not extracted again.
pub fn stamp(meta: &std::fs::Metadata) -> u64 {
    let modified = meta.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok());
    modified.map_or(0, |d| d.as_nanos() as u64) ^ meta.len().rotate_left(40)
}

pub fn photos_under(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let mut entries: Vec<PathBuf> =
        std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?.filter_map(|e| e.ok().map(|e| e.path())).collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            photos_under(&path, out)?;
        } else {
            out.push(path);
        }
    }
    Ok(())
}

/// DIR/<photo name>.json for each photo; two photos that would write the same file are an
/// error before any work.
pub fn batch_outputs(paths: &[PathBuf], dir: &Path) -> Result<Vec<PathBuf>> {
    let mut seen = std::collections::HashMap::new();
    let mut outputs = Vec::with_capacity(paths.len());
    for p in paths {
        let name = p.file_stem().unwrap_or_default().to_string_lossy();
        let out = dir.join(format!("{name}.json"));
        if let Some(first) = seen.insert(out.clone(), p) {
            return Err(Error::InvalidArgument(format!(
                "{} and {} would both write {}",
                first.display(),
                p.display(),
                out.display()
            )));
        }
        outputs.push(out);
    }
    Ok(outputs)
}
