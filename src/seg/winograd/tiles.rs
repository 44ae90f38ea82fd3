//! The tile code both Winograd forms share, as a macro expanded once per form and instruction
//! set (`transforms.rs` for stride 1, `polyphase.rs` for stride 2), around each form's one-axis
//! transforms `bt` and `at`.

/// The tile code of one form's transforms on one instruction set, around the form's one-axis
/// `bt` and `at` (defined by the module that expands this: `transforms`, `polyphase`): the
/// input window of a tile is `$edge` pixels a side at `$s` times its output origin minus the
/// padding, `B^T d B` goes column by column then row by row, `A^T m A` the same way, and `input` /
/// `output` walk the tiles of a part and the channels of each tile in vectors of `$l` (`$v`), the
/// leftover channels through the `portable` module's blocks.
macro_rules! tile_drivers {
    ($v:ty, $l:expr, $load:path, $store:path, $add:path, $zero:path, $edge:expr, $s:expr, $(#[$attr:meta])*) => {
        /// `V[p][slot][c0..] = (B^T d B)[p]` for one tile of the NHWC `image` (zero padding 1),
        /// position `p` at `p stride` floats into `v`.
        ///
        /// # Safety
        /// `image` holds `g.h g.w` pixels `g.px` floats apart, `v` `$edge^2 stride` with
        /// `stride >= (slot + 1) c`, and `c0 + $l <= c <= g.px`.
        #[inline(always)]
        pub(super) unsafe fn block_in(image: *const f32, g: Geometry, c: usize, c0: usize, at_: TileAt, stride: usize, v: *mut f32) {
            let z = $zero();
            let mut r = [[z; $edge]; $edge];
            for j in 0..$edge {
                let x = ($s * at_.x0 + j).wrapping_sub(1);
                let mut d = [z; $edge];
                if x < g.w {
                    for (i, di) in d.iter_mut().enumerate() {
                        let y = ($s * at_.y0 + i).wrapping_sub(1);
                        if y < g.h {
                            *di = $load(image.add((y * g.w + x) * g.px + c0));
                        }
                    }
                }
                for (k, o) in bt(d).into_iter().enumerate() {
                    r[k][j] = o;
                }
            }
            for (k, row) in r.into_iter().enumerate() {
                for (l, o) in bt(row).into_iter().enumerate() {
                    $store(v.add((k * $edge + l) * stride + at_.slot * c + c0), o);
                }
            }
        }

        /// `image = A^T M_t A + bias` for channels `c0..` of one tile, cropped to the output.
        ///
        /// # Safety
        /// `m` holds `$edge^2 stride` floats (position `p` at `p stride`, `stride >= (slot + 1)
        /// c`), `bias` `c`, `image` `g.ho() g.wo() c`, and `c0 + $l <= c`.
        #[inline(always)]
        #[allow(clippy::too_many_arguments)]
        pub(super) unsafe fn block_out(m: *const f32, g: Geometry, c: usize, c0: usize, at_: TileAt, stride: usize, bias: *const f32, image: *mut f32) {
            let z = $zero();
            let mut r = [[z; $edge]; M];
            for j in 0..$edge {
                let mut s: [$v; $edge] = [z; $edge];
                for (i, si) in s.iter_mut().enumerate() {
                    *si = $load(m.add((i * $edge + j) * stride + at_.slot * c + c0));
                }
                for (k, o) in at(s).into_iter().enumerate() {
                    r[k][j] = o;
                }
            }
            let b = $load(bias.add(c0));
            let (ho, wo) = (g.ho(), g.wo());
            for (k, row) in r.into_iter().enumerate() {
                let y = at_.y0 + k;
                if y >= ho {
                    break;
                }
                for (l, o) in at(row).into_iter().enumerate() {
                    let x = at_.x0 + l;
                    if x < wo {
                        $store(image.add((y * wo + x) * c + c0), $add(o, b));
                    }
                }
            }
        }

        /// `V[p][slot][c] = (B^T d_t B)[p]` for every position `p` of the tiles `part` of the
        /// NHWC `input`, each in its slot of `v` (`slots`).
        ///
        /// # Safety
        /// The CPU runs this module's instruction set; `input` holds `g.n g.h g.w` pixels of `c`
        /// channels `g.px` floats apart and `v` a stride of `slots.stride` per position, of
        /// which this call writes only the slots of `part`.
        $(#[$attr])*
        pub(in crate::seg::winograd) unsafe fn input(input: &[f32], g: Geometry, c: usize, v: *mut f32, slots: Slots, part: Range<usize>) {
            let (stride, plane) = (slots.stride, g.h * g.w * g.px);
            for (b, at_) in tiles_of(g, slots.first, part) {
                let image = input.as_ptr().add(b * plane);
                let (mut c0, full) = (0, c - c % $l);
                while c0 < full {
                    block_in(image, g, c, c0, at_, stride, v);
                    c0 += $l;
                }
                for c0 in c0..c {
                    super::portable::block_in(image, g, c, c0, at_, stride, v);
                }
            }
        }

        /// `out = A^T M_t A + bias` for the tiles `part` (each read from its slot of `m`),
        /// cropped to the output (NHWC).
        ///
        /// # Safety
        /// The CPU runs this module's instruction set; `m` holds a stride of `slots.stride` per
        /// position, `bias` `c` and `out` `g.n g.ho() g.wo() c`, of which this call writes only
        /// the pixels of the tiles `part`.
        $(#[$attr])*
        pub(in crate::seg::winograd) unsafe fn output(m: &[f32], g: Geometry, c: usize, bias: &[f32], out: *mut f32, slots: Slots, part: Range<usize>) {
            let (stride, plane) = (slots.stride, g.ho() * g.wo() * c);
            for (b, at_) in tiles_of(g, slots.first, part) {
                let image = out.add(b * plane);
                let (mut c0, full) = (0, c - c % $l);
                while c0 < full {
                    block_out(m.as_ptr(), g, c, c0, at_, stride, bias.as_ptr(), image);
                    c0 += $l;
                }
                for c0 in c0..c {
                    super::portable::block_out(m.as_ptr(), g, c, c0, at_, stride, bias.as_ptr(), image);
                }
            }
        }
    };
}
