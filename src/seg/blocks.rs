//! YOLO11 CSP blocks: Bottleneck, C3k, C3k2 and SPPF (channel arithmetic as in Ultralytics 8.3.0).
use super::conv::{Conv, FoldBn, InferLayout};
use tch::nn::{self, ModuleT};
use tch::Tensor;

/// `Bottleneck(c1, c2, shortcut, k, e)`: Conv k0 c1→h, Conv k1 h→c2 with `h = int(c2*e)`;
/// residual when `shortcut && c1 == c2`. Paths `cv1`, `cv2`.
#[derive(Debug)]
pub(super) struct Bottleneck {
    cv1: Conv,
    cv2: Conv,
    add: bool,
}

impl Bottleneck {
    pub(super) fn new(p: &nn::Path, c1: i64, c2: i64, shortcut: bool, k: (i64, i64), e: f64) -> Self {
        let h = hidden(c2, e);
        Self {
            cv1: Conv::new(&(p / "cv1"), c1, h, k.0, 1),
            cv2: Conv::new(&(p / "cv2"), h, c2, k.1, 1),
            add: shortcut && c1 == c2,
        }
    }
}

impl FoldBn for Bottleneck {
    fn fold_bn(&mut self, l: &InferLayout) {
        self.cv1.fold_bn(l);
        self.cv2.fold_bn(l);
    }
}

impl ModuleT for Bottleneck {
    /// `(B, c1, H, W) → (B, c2, H, W)`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let ys = xs.apply_t(&self.cv1, train).apply_t(&self.cv2, train);
        if self.add {
            xs + ys
        } else {
            ys
        }
    }
}

/// `C3k(c1, c2, n, shortcut, e, k)`: CSP with 3 convs. `c_ = int(c2*e)`; cv1 (c1→c_) then n
/// Bottleneck(c_, c_, k×k, e=1); cv2 (c1→c_) on the input; cv3 over the concat (2c_→c2).
/// Paths `cv1`, `cv2`, `cv3`, `m.{i}`.
#[derive(Debug)]
pub(super) struct C3k {
    cv1: Conv,
    cv2: Conv,
    cv3: Conv,
    m: Vec<Bottleneck>,
}

impl C3k {
    pub(super) fn new(p: &nn::Path, c1: i64, c2: i64, n: i64, shortcut: bool, e: f64, k: i64) -> Self {
        let c_ = hidden(c2, e);
        let m = (0..n)
            .map(|i| Bottleneck::new(&(p / "m" / i), c_, c_, shortcut, (k, k), 1.0))
            .collect();
        Self {
            cv1: Conv::new(&(p / "cv1"), c1, c_, 1, 1),
            cv2: Conv::new(&(p / "cv2"), c1, c_, 1, 1),
            cv3: Conv::new(&(p / "cv3"), 2 * c_, c2, 1, 1),
            m,
        }
    }
}

impl FoldBn for C3k {
    fn fold_bn(&mut self, l: &InferLayout) {
        for c in [&mut self.cv1, &mut self.cv2, &mut self.cv3] {
            c.fold_bn(l);
        }
        self.m.iter_mut().for_each(|b| b.fold_bn(l));
    }
}

impl ModuleT for C3k {
    /// `(B, c1, H, W) → (B, c2, H, W)`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let a = self
            .m
            .iter()
            .fold(xs.apply_t(&self.cv1, train), |y, b| y.apply_t(b, train));
        let b = xs.apply_t(&self.cv2, train);
        Tensor::cat(&[a, b], 1).apply_t(&self.cv3, train)
    }
}

/// `C3k2(c1, c2, n, c3k, e, shortcut)`: C2f wiring with `c = int(c2*e)`: cv1 1x1 c1→2c split in
/// halves; n inner blocks chained on the last half, each output kept; cv2 1x1 over (2+n)c → c2.
/// The inner block is Bottleneck(c, c, 3x3, e=0.5), or C3k(c, c, n=2) when `c3k`.
/// Paths `cv1`, `cv2`, `m.{i}`.
#[derive(Debug)]
pub struct C3k2 {
    cv1: Conv,
    cv2: Conv,
    m: Vec<C3k2Inner>,
}

/// The inner block of a [`C3k2`].
#[derive(Debug)]
enum C3k2Inner {
    Bottleneck(Box<Bottleneck>),
    C3k(Box<C3k>),
}

impl C3k2Inner {
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        match self {
            C3k2Inner::Bottleneck(b) => b.forward_t(xs, train),
            C3k2Inner::C3k(b) => b.forward_t(xs, train),
        }
    }
}

impl C3k2 {
    pub fn new(p: &nn::Path, c1: i64, c2: i64, n: i64, c3k: bool, e: f64, shortcut: bool) -> Self {
        let c = hidden(c2, e);
        let m = (0..n)
            .map(|i| {
                let q = p / "m" / i;
                if c3k {
                    C3k2Inner::C3k(Box::new(C3k::new(&q, c, c, 2, shortcut, 0.5, 3)))
                } else {
                    C3k2Inner::Bottleneck(Box::new(Bottleneck::new(&q, c, c, shortcut, (3, 3), 0.5)))
                }
            })
            .collect();
        Self {
            cv1: Conv::new(&(p / "cv1"), c1, 2 * c, 1, 1),
            cv2: Conv::new(&(p / "cv2"), (2 + n) * c, c2, 1, 1),
            m,
        }
    }
}

impl FoldBn for C3k2 {
    fn fold_bn(&mut self, l: &InferLayout) {
        self.cv1.fold_bn(l);
        self.cv2.fold_bn(l);
        for b in &mut self.m {
            match b {
                C3k2Inner::Bottleneck(b) => b.fold_bn(l),
                C3k2Inner::C3k(b) => b.fold_bn(l),
            }
        }
    }
}

impl ModuleT for C3k2 {
    /// `(B, c1, H, W) → (B, c2, H, W)`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let mut ys = xs.apply_t(&self.cv1, train).chunk(2, 1);
        for block in &self.m {
            let y = block.forward_t(&ys[ys.len() - 1], train);
            ys.push(y);
        }
        Tensor::cat(&ys, 1).apply_t(&self.cv2, train)
    }
}

/// `SPPF(c1, c2, k)`: cv1 1x1 c1→c1/2, three k×k stride-1 max pools in series, cv2 1x1 over
/// [x, p1, p2, p3] → c2. Paths `cv1`, `cv2`.
#[derive(Debug)]
pub(super) struct Sppf {
    cv1: Conv,
    cv2: Conv,
    k: i64,
}

impl Sppf {
    pub(super) fn new(p: &nn::Path, c1: i64, c2: i64, k: i64) -> Self {
        let c_ = c1 / 2;
        Self {
            cv1: Conv::new(&(p / "cv1"), c1, c_, 1, 1),
            cv2: Conv::new(&(p / "cv2"), 4 * c_, c2, 1, 1),
            k,
        }
    }
}

impl FoldBn for Sppf {
    fn fold_bn(&mut self, l: &InferLayout) {
        self.cv1.fold_bn(l);
        self.cv2.fold_bn(l);
    }
}

impl ModuleT for Sppf {
    /// `(B, c1, H, W) → (B, c2, H, W)`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let k = self.k;
        let mut ys = vec![xs.apply_t(&self.cv1, train)];
        for _ in 0..3 {
            let y = ys[ys.len() - 1].max_pool2d([k, k], [1, 1], [k / 2, k / 2], [1, 1], false);
            ys.push(y);
        }
        Tensor::cat(&ys, 1).apply_t(&self.cv2, train)
    }
}

/// `int(c * e)` as Python computes it.
pub(crate) fn hidden(c: i64, e: f64) -> i64 {
    (c as f64 * e) as i64
}
