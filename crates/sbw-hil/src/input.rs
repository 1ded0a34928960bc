//! Reading an input file (a configuration, a scenario, a preset): a
//! regular file of at most [`MAX_INPUT_BYTES`], read once. A FIFO, a
//! device (`/dev/zero`), a directory or a larger file is refused with its
//! path and the reason, never read: no input can block the reader or make
//! it allocate without bound.

use std::io::Read;
use std::path::Path;

/// The largest input file, bytes (1 MiB: the shipped configurations and
/// scenarios are a few KiB; a driver table of 10,000 rows fits).
pub const MAX_INPUT_BYTES: u64 = 1 << 20;

/// Why an input file was not read.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// It could not be opened or read.
    #[error("cannot read: {0}")]
    Io(#[from] std::io::Error),
    /// It is a FIFO, a device, a socket or a directory.
    #[error("not a regular file ({0}): give a file")]
    NotAFile(&'static str),
    /// It is larger than [`MAX_INPUT_BYTES`].
    #[error("{size} bytes is too large: expected at most {max} bytes")]
    TooLarge {
        /// Its size (or the bytes read before stopping).
        size: u64,
        /// [`MAX_INPUT_BYTES`].
        max: u64,
    },
    /// It is not UTF-8.
    #[error("not UTF-8 text: {0}")]
    NotText(#[from] std::string::FromUtf8Error),
}

fn kind(t: std::fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a file"
    }
}

/// Reads `path` as text: a regular file (symbolic links followed) of at
/// most [`MAX_INPUT_BYTES`].
pub fn read_text(path: &Path) -> Result<String, InputError> {
    use std::os::unix::fs::OpenOptionsExt;
    // stat first: opening a FIFO for reading would block until a writer
    let meta = std::fs::metadata(path)?;
    if !meta.is_file() {
        return Err(InputError::NotAFile(kind(meta.file_type())));
    }
    if meta.len() > MAX_INPUT_BYTES {
        return Err(InputError::TooLarge {
            size: meta.len(),
            max: MAX_INPUT_BYTES,
        });
    }
    // O_NONBLOCK: the path may have been replaced by a FIFO since the stat
    let f = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)?;
    let meta = f.metadata()?;
    if !meta.is_file() {
        return Err(InputError::NotAFile(kind(meta.file_type())));
    }
    let mut bytes = Vec::new();
    f.take(MAX_INPUT_BYTES + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > MAX_INPUT_BYTES {
        return Err(InputError::TooLarge {
            size: bytes.len() as u64,
            max: MAX_INPUT_BYTES,
        });
    }
    Ok(String::from_utf8(bytes)?)
}

/// A TOML parse error of `text` as `line L, column C: message`: where and
/// what, never the file's contents (the file may be any file a path
/// names, `/etc/shadow` included).
pub fn toml_error(text: &str, e: &toml::de::Error) -> String {
    // the error without the input renders its message and the key path
    // (`in \`driver\``) but not the offending line
    let mut bare = e.clone();
    bare.set_input(None);
    let msg = bare.to_string().trim_end().replace('\n', "; ");
    match e.span() {
        Some(span) => {
            let before = text.get(..span.start.min(text.len())).unwrap_or("");
            let line = before.matches('\n').count() + 1;
            let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
            format!("line {line}, column {column}: {msg}")
        }
        None => msg,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_fifos_directories_and_large_files_are_refused_unread() {
        let d = std::env::temp_dir().join(format!("sbw-input-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        let fifo = d.join("fifo.toml");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let big = d.join("big.toml");
        std::fs::write(&big, vec![b'#'; MAX_INPUT_BYTES as usize + 1]).unwrap();
        let fits = d.join("fits.toml");
        std::fs::write(&fits, vec![b'#'; MAX_INPUT_BYTES as usize]).unwrap();
        let cases: [(&Path, &str); 4] = [
            (
                Path::new("/dev/zero"),
                "not a regular file (a character device)",
            ),
            (&fifo, "not a regular file (a FIFO)"),
            (&d, "not a regular file (a directory)"),
            (
                &big,
                "1048577 bytes is too large: expected at most 1048576 bytes",
            ),
        ];
        for (p, want) in cases {
            let e = read_text(p).expect_err("refused").to_string();
            assert!(e.contains(want), "{}: {e}", p.display());
        }
        assert_eq!(read_text(&fits).unwrap().len(), MAX_INPUT_BYTES as usize);
        assert!(matches!(
            read_text(&d.join("absent.toml")),
            Err(InputError::Io(_))
        ));
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_toml_error_says_where_and_what_but_never_echoes_the_file() {
        let text = "a = 1\nsecret:x:19000:0:99999:7:::\n";
        let e = toml::from_str::<toml::Table>(text).unwrap_err();
        let m = toml_error(text, &e);
        assert!(m.starts_with("line 2, column "), "{m}");
        assert!(!m.contains("secret") && !m.contains("19000"), "{m}");
    }
}
