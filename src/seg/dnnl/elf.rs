//! Which loaded library exports a symbol, and reading that library's full ELF symbol table
//! (`.symtab`), where libtorch keeps the oneDNN functions it does not export.
use std::ffi::CStr;

/// The load address of `symbol` and the file of the loaded library that exports it, if the
/// dynamic linker knows both.
pub(in crate::seg) fn library_of(symbol: &CStr) -> Option<(usize, std::path::PathBuf)> {
    // SAFETY: dlsym/dladdr read the dynamic linker's tables; `info` is written by dladdr
    unsafe {
        let addr = libc::dlsym(libc::RTLD_DEFAULT, symbol.as_ptr());
        if addr.is_null() {
            return None;
        }
        let mut info: libc::Dl_info = std::mem::zeroed();
        if libc::dladdr(addr, &mut info) == 0 || info.dli_fname.is_null() {
            return None;
        }
        let file =
            <std::ffi::OsStr as std::os::unix::ffi::OsStrExt>::from_bytes(CStr::from_ptr(info.dli_fname).to_bytes());
        Some((addr as usize, file.into()))
    }
}

/// The load addresses of `names` (each a function in the library that exports `anchor`), or
/// `None` if any is missing or the library has no readable symbol table.
pub(super) fn resolve(anchor: &CStr, names: &[&str]) -> Option<Vec<usize>> {
    let (addr, path) = library_of(anchor)?;
    let file = std::fs::File::open(path).ok()?;
    let map = Mapped::new(&file)?;
    let mut want: Vec<&[u8]> = names.iter().map(|n| n.as_bytes()).collect();
    want.push(anchor.to_bytes());
    let values = lookup(map.bytes(), &want)?;
    let bias = addr.checked_sub(*values.last()? as usize)?;
    Some(values[..names.len()].iter().map(|&v| bias + v as usize).collect())
}

/// A read-only private mapping of a whole file.
struct Mapped(*mut libc::c_void, usize);

impl Mapped {
    fn new(file: &std::fs::File) -> Option<Self> {
        use std::os::fd::AsRawFd;
        let len = usize::try_from(file.metadata().ok()?.len()).ok()?;
        if len == 0 {
            return None;
        }
        // SAFETY: a fresh read-only mapping of an open file; unmapped on drop
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ,
                libc::MAP_PRIVATE,
                file.as_raw_fd(),
                0,
            )
        };
        (p != libc::MAP_FAILED).then_some(Mapped(p, len))
    }

    fn bytes(&self) -> &[u8] {
        // SAFETY: the mapping is `self.1` bytes long and lives as long as `self`
        unsafe { std::slice::from_raw_parts(self.0 as *const u8, self.1) }
    }
}

impl Drop for Mapped {
    fn drop(&mut self) {
        // SAFETY: our own mapping, unmapped once
        unsafe { libc::munmap(self.0, self.1) };
    }
}

fn u16_at(b: &[u8], at: usize) -> Option<u16> {
    Some(u16::from_le_bytes(b.get(at..at + 2)?.try_into().ok()?))
}
fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
}
fn u64_at(b: &[u8], at: usize) -> Option<u64> {
    Some(u64::from_le_bytes(b.get(at..at + 8)?.try_into().ok()?))
}

const SHT_SYMTAB: u32 = 2;
const STT_FUNC: u8 = 2;

/// The `st_value` of each defined function named in `want`, from the `.symtab` of the 64-bit
/// little-endian ELF image `b`; `None` if the image is not one, has no such table, or lacks a
/// name.
pub(super) fn lookup(b: &[u8], want: &[&[u8]]) -> Option<Vec<u64>> {
    if b.get(..6)? != b"\x7fELF\x02\x01" {
        return None; // not ELF64, little-endian
    }
    let shoff = usize::try_from(u64_at(b, 0x28)?).ok()?;
    let shentsize = usize::from(u16_at(b, 0x3a)?);
    let shnum = usize::from(u16_at(b, 0x3c)?);
    if shentsize < 64 {
        return None;
    }
    let section = |i: usize| -> Option<(u32, usize, usize, usize, usize)> {
        let at = shoff.checked_add(i.checked_mul(shentsize)?)?;
        Some((
            u32_at(b, at + 4)?,                         // sh_type
            usize::try_from(u64_at(b, at + 24)?).ok()?, // sh_offset
            usize::try_from(u64_at(b, at + 32)?).ok()?, // sh_size
            u32_at(b, at + 40)? as usize,               // sh_link
            usize::try_from(u64_at(b, at + 56)?).ok()?, // sh_entsize
        ))
    };
    let (_, off, size, link, entsize) = (0..shnum).filter_map(section).find(|s| s.0 == SHT_SYMTAB)?;
    if entsize < 24 {
        return None;
    }
    let (_, str_off, str_size, _, _) = section(link)?;
    let strtab = b.get(str_off..str_off.checked_add(str_size)?)?;
    let symtab = b.get(off..off.checked_add(size)?)?;
    let mut found: Vec<Option<u64>> = vec![None; want.len()];
    let mut first = [false; 256];
    for w in want {
        first[usize::from(*w.first()?)] = true;
    }
    for sym in symtab.chunks_exact(entsize) {
        let info = sym[4];
        let shndx = u16::from_le_bytes([sym[6], sym[7]]);
        if info & 0xf != STT_FUNC || shndx == 0 {
            continue;
        }
        let name_at = u32::from_le_bytes(sym[0..4].try_into().ok()?) as usize;
        let Some(rest) = strtab.get(name_at..) else { continue };
        if !rest.first().is_some_and(|&c| first[usize::from(c)]) {
            continue; // (most names are C++ ones, `_Z...`)
        }
        // (a prefix test and the terminator: no scan of the long C++ names)
        if let Some(i) = want
            .iter()
            .position(|w| rest.starts_with(w) && rest.get(w.len()) == Some(&0))
        {
            found[i] = Some(u64::from_le_bytes(sym[8..16].try_into().ok()?));
        }
    }
    found.into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A minimal ELF64 image: a symbol table (linked to its string table) holding `syms`
    /// (name, ELF symbol type, value).
    fn tiny_elf(syms: &[(&str, u8, u64)]) -> Vec<u8> {
        let mut strtab = vec![0u8];
        let mut symtab = vec![0u8; 24]; // the null symbol
        for &(name, kind, value) in syms {
            let at = strtab.len() as u32;
            strtab.extend_from_slice(name.as_bytes());
            strtab.push(0);
            let mut s = [0u8; 24];
            s[0..4].copy_from_slice(&at.to_le_bytes());
            s[4] = 0x10 | kind; // global binding
            s[6..8].copy_from_slice(&1u16.to_le_bytes()); // defined in section 1
            s[8..16].copy_from_slice(&value.to_le_bytes());
            symtab.extend_from_slice(&s);
        }
        let str_off = 64;
        let sym_off = str_off + strtab.len();
        let sh_off = sym_off + symtab.len();
        let mut b = vec![0u8; 64];
        b[..6].copy_from_slice(b"\x7fELF\x02\x01");
        b[0x28..0x30].copy_from_slice(&(sh_off as u64).to_le_bytes());
        b[0x3a..0x3c].copy_from_slice(&64u16.to_le_bytes());
        b[0x3c..0x3e].copy_from_slice(&3u16.to_le_bytes());
        b.extend_from_slice(&strtab);
        b.extend_from_slice(&symtab);
        let header = |kind: u32, off: usize, size: usize, link: u32, entsize: u64| {
            let mut h = [0u8; 64];
            h[4..8].copy_from_slice(&kind.to_le_bytes());
            h[24..32].copy_from_slice(&(off as u64).to_le_bytes());
            h[32..40].copy_from_slice(&(size as u64).to_le_bytes());
            h[40..44].copy_from_slice(&link.to_le_bytes());
            h[56..64].copy_from_slice(&entsize.to_le_bytes());
            h
        };
        b.extend_from_slice(&[0u8; 64]); // the null section
        b.extend_from_slice(&header(2, sym_off, symtab.len(), 2, 24)); // .symtab
        b.extend_from_slice(&header(3, str_off, strtab.len(), 0, 0)); // .strtab
        b
    }

    #[test]
    fn the_symbol_table_reader_finds_functions_and_refuses_the_rest() {
        let image = tiny_elf(&[
            ("dnnl_a", 2, 0x1000),
            ("dnnl_ab", 2, 0x2000),
            ("dnnl_obj", 1, 0x3000),
            ("aoti_b", 2, 0x40),
        ]);
        assert_eq!(
            lookup(&image, &[b"dnnl_ab", b"aoti_b", b"dnnl_a"]),
            Some(vec![0x2000, 0x40, 0x1000])
        );
        // a name missing, or present only as data, is no answer
        assert_eq!(lookup(&image, &[b"dnnl_a", b"dnnl_c"]), None);
        assert_eq!(lookup(&image, &[b"dnnl_obj"]), None);
        // anything that is not a whole ELF64 image: None, never a panic
        assert_eq!(lookup(b"not an ELF file at all", &[b"dnnl_a"]), None);
        for cut in [3, 40, 70, image.len() - 1] {
            assert_eq!(lookup(&image[..cut], &[b"dnnl_a"]), None, "cut at {cut}");
        }
    }
}
