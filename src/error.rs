use thiserror::Error;

/// Everything that can go wrong, with a message fit for an end user, in kinds a caller can act
/// on; [`Error::code`] names the kind for JavaScript and scripts.
#[derive(Debug, Error)]
pub enum Error {
    /// A file that could not be read: missing, unreadable, a folder, too large to read.
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// Another error, naming the file it came from.
    #[error("{path}: {source}")]
    File {
        path: String,
        #[source]
        source: Box<Error>,
    },
    /// Not an image this build decodes, or a damaged one.
    #[error("not a supported image: {0}")]
    Decode(String),
    /// A file of ours (an index, features, a cache) that is cut short, damaged, or of another
    /// format version.
    #[error("{0}")]
    Damaged(String),
    #[error("image is {width}x{height} pixels; at least {min}x{min} are needed")]
    ImageTooSmall { width: u32, height: u32, min: u32 },
    #[error("image is {width}x{height} pixels; at most {max} pixels per side are accepted")]
    ImageTooLarge { width: u32, height: u32, max: u32 },
    #[error("image is {width}x{height} pixels ({:.1} MP); at most {:.1} MP are decoded (the max-pixels option)", *width as f64 * *height as f64 / 1e6, *max_pixels as f64 / 1e6)]
    TooManyPixels { width: u32, height: u32, max_pixels: u64 },
    /// Weights or heads that are missing, damaged or of another network.
    #[error("weights: {0}")]
    Weights(String),
    /// Features or an index made with other weights, heads or descriptor settings: their
    /// scores would mean nothing against these.
    #[error("{0}")]
    OtherExtraction(String),
    /// An option of [`crate::Config`] that is unknown or out of its range.
    #[error("invalid option: {0}")]
    InvalidOption(String),
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    #[error("backend: {0}")]
    Backend(String),
    /// A progress callback asked to stop, or failed.
    #[error("stopped: {0}")]
    Stopped(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// The stable name of the error's kind (JavaScript's `error.code`): `io`, `write`,
    /// `unsupported-image`, `damaged-file`, `image-too-small`, `image-too-large`, `weights`,
    /// `other-extraction`, `invalid-option`, `invalid-argument`, `backend`, `stopped`. An error
    /// naming its file has the code of what went wrong in it.
    pub fn code(&self) -> &'static str {
        match self {
            Self::Io { .. } => "io",
            Self::Write { .. } => "write",
            Self::File { source, .. } => source.code(),
            Self::Decode(_) => "unsupported-image",
            Self::Damaged(_) => "damaged-file",
            Self::ImageTooSmall { .. } => "image-too-small",
            Self::ImageTooLarge { .. } | Self::TooManyPixels { .. } => "image-too-large",
            Self::Weights(_) => "weights",
            Self::OtherExtraction(_) => "other-extraction",
            Self::InvalidOption(_) => "invalid-option",
            Self::InvalidArgument(_) => "invalid-argument",
            Self::Backend(_) => "backend",
            Self::Stopped(_) => "stopped",
        }
    }

    /// Every code [`Error::code`] gives, for the package's documentation and its test.
    pub const CODES: &[&str] = &[
        "io",
        "write",
        "unsupported-image",
        "damaged-file",
        "image-too-small",
        "image-too-large",
        "weights",
        "other-extraction",
        "invalid-option",
        "invalid-argument",
        "backend",
        "stopped",
    ];

    /// The same error, naming the file it came from.
    pub fn in_file(self, path: &std::path::Path) -> Self {
        match self {
            Self::Io { .. } | Self::File { .. } => self,
            other => Self::File { path: path.display().to_string(), source: Box::new(other) },
        }
    }

    pub fn write(path: impl AsRef<std::path::Path>, err: std::io::Error) -> Self {
        Self::Write { path: path.as_ref().display().to_string(), source: err }
    }

    pub fn io(path: impl AsRef<std::path::Path>, err: std::io::Error) -> Self {
        Self::Io { path: path.as_ref().display().to_string(), source: err }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_error_keeps_the_code_and_the_source_of_what_failed_in_it() {
        let e = Error::Damaged("index file truncated".into()).in_file(std::path::Path::new("a.idx"));
        assert_eq!((e.code(), e.to_string().as_str()), ("damaged-file", "a.idx: index file truncated"));
        assert!(std::error::Error::source(&e).is_some());
        let io = Error::io("b.jpg", std::io::Error::new(std::io::ErrorKind::NotFound, "gone"));
        assert_eq!((io.code(), io.to_string().as_str()), ("io", "cannot read b.jpg: gone"));
        assert!(std::error::Error::source(&io).is_some_and(|s| s.to_string() == "gone"));
        let codes = [
            Error::Decode(String::new()),
            Error::ImageTooSmall { width: 1, height: 1, min: 32 },
            Error::Weights(String::new()),
            Error::OtherExtraction(String::new()),
            Error::InvalidOption(String::new()),
            Error::Stopped(String::new()),
        ]
        .map(|e| e.code());
        assert!(codes.iter().all(|c| Error::CODES.contains(c)), "{codes:?}");
    }

    #[test]
    fn the_typescript_types_and_the_package_readme_list_every_code() {
        let types = include_str!("web/types.d.ts");
        let types = types.lines().find(|l| l.starts_with("export type ErrorCode")).expect("the ErrorCode type");
        let readme = include_str!("../npm/README.md");
        for code in Error::CODES {
            assert!(types.contains(&format!("\"{code}\"")), "{code} is missing from the TypeScript ErrorCode");
            assert!(readme.contains(&format!("`{code}`")), "{code} is missing from npm/README.md");
        }
        assert_eq!(types.matches('|').count() + 1, Error::CODES.len(), "ErrorCode lists a code the library has not");
    }
}
