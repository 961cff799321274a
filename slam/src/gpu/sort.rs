//! Host side of the multi-block prefix sum and the stable LSD radix sort.
//!
//! Prefix sum (reduce-then-scan): `prefix_sum_scan` scans blocks of 256 in place and writes each
//! block's total; the totals are scanned recursively the same way (one more level per factor of
//! 256) and `prefix_sum_add` adds them back. Any length works, and the grand total is left in the
//! top level's block-sum buffer.
//!
//! Radix sort: 4-bit passes, least significant first, each `radix_count` (per-block digit
//! histograms, digit-major), a prefix sum of the histograms, and `radix_scatter` (stable rank
//! within the block). Keys and values ping-pong between two buffer pairs. Stability of every pass
//! makes the whole sort stable, which the (tile, depth) order relies on.

use super::context::{GpuContext, RasterError};
use super::kernels::{GrowBuffer, Kernel, KernelName, RADIX, RADIX_BITS, Recorder, WORKGROUP_SIZE, grid_1d};

/// The four sort kernels and the scratch buffers they reuse across calls.
#[derive(Debug)]
pub(crate) struct Sorter {
    scan: Kernel,
    add: Kernel,
    count: Kernel,
    scatter: Kernel,
    /// Block sums of each prefix-sum level.
    levels: Vec<GrowBuffer>,
    /// Digit histograms of one radix pass.
    histogram: GrowBuffer,
}

/// Where a prefix sum left its grand total: word `0` of this buffer.
pub(crate) type Total = wgpu::Buffer;

impl Sorter {
    pub(crate) fn new(ctx: &GpuContext) -> Result<Self, RasterError> {
        Ok(Self {
            scan: Kernel::new(ctx, KernelName::PrefixSumScan)?,
            add: Kernel::new(ctx, KernelName::PrefixSumAdd)?,
            count: Kernel::new(ctx, KernelName::RadixCount)?,
            scatter: Kernel::new(ctx, KernelName::RadixScatter)?,
            levels: Vec::new(),
            histogram: GrowBuffer::new("radix histogram"),
        })
    }

    /// Records an in-place exclusive prefix sum of the first `n` (> 0) words of `data`.
    pub(crate) fn prefix_sum(
        &mut self,
        rec: &mut Recorder<'_>,
        data: &wgpu::Buffer,
        n: u32,
    ) -> Result<Total, RasterError> {
        self.prefix_sum_level(rec, data, n, 0)
    }

    fn prefix_sum_level(
        &mut self,
        rec: &mut Recorder<'_>,
        data: &wgpu::Buffer,
        n: u32,
        level: usize,
    ) -> Result<Total, RasterError> {
        let blocks = n.div_ceil(WORKGROUP_SIZE);
        while self.levels.len() <= level {
            self.levels.push(GrowBuffer::new("prefix-sum block sums"));
        }
        let sums = self.levels[level].ensure(rec.ctx(), 4 * u64::from(blocks))?;
        rec.dispatch(&self.scan, &[n, 0, 0, 0], &[data, &sums], grid_1d(blocks));
        if blocks == 1 {
            return Ok(sums);
        }
        let total = self.prefix_sum_level(rec, &sums, blocks, level + 1)?;
        rec.dispatch(&self.add, &[n, 0, 0, 0], &[data, &sums], grid_1d(blocks));
        Ok(total)
    }

    /// Records a stable sort of the first `n` (key, value) pairs by the low `bits` bits of the
    /// key. Returns the index (0 or 1) of the pair of buffers holding the result.
    pub(crate) fn radix_sort(
        &mut self,
        rec: &mut Recorder<'_>,
        keys: [&wgpu::Buffer; 2],
        values: [&wgpu::Buffer; 2],
        n: u32,
        bits: u32,
    ) -> Result<usize, RasterError> {
        let blocks = n.div_ceil(WORKGROUP_SIZE);
        let histogram = self.histogram.ensure(rec.ctx(), 4 * u64::from(RADIX * blocks.max(1)))?;
        let mut src = 0;
        if n == 0 {
            return Ok(src);
        }
        for pass in 0..bits.div_ceil(RADIX_BITS) {
            let shift = pass * RADIX_BITS;
            let uniform = [n, shift, blocks, 0];
            rec.dispatch(&self.count, &uniform, &[keys[src], &histogram], grid_1d(blocks));
            self.prefix_sum(rec, &histogram, RADIX * blocks)?;
            let dst = 1 - src;
            rec.dispatch(
                &self.scatter,
                &uniform,
                &[keys[src], values[src], &histogram, keys[dst], values[dst]],
                grid_1d(blocks),
            );
            src = dst;
        }
        Ok(src)
    }
}

/// Bits needed to represent every value below `n` (at least 1).
pub(crate) fn bits_for(n: u32) -> u32 {
    (32 - n.saturating_sub(1).leading_zeros()).max(1)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::geom::test_rng::SplitMix64;
    use crate::gpu::kernels::Readback;
    use crate::gpu::tests::test_context;

    fn upload(ctx: &GpuContext, buffer: &mut GrowBuffer, words: &[u32]) -> wgpu::Buffer {
        let b = buffer.ensure(ctx, 4 * words.len() as u64).unwrap();
        ctx.queue.write_buffer(&b, 0, bytemuck::cast_slice(words));
        b
    }

    #[test]
    fn gpu_prefix_sum_matches_running_sum_for_many_lengths() {
        let Some(ctx) = test_context() else { return };
        let mut sorter = Sorter::new(&ctx).unwrap();
        let mut slots = Vec::new();
        let mut readback = Readback::new();
        let mut input = GrowBuffer::new("input");
        let mut rng = SplitMix64::new(1);
        // One block, exactly one block, one past, two levels, a ragged three-level length.
        for n in [1u32, 7, 255, 256, 257, 1000, 65_536, 65_537, 70_001] {
            let data: Vec<u32> = (0..n).map(|_| (rng.next_u64() % 17) as u32).collect();
            let buffer = upload(&ctx, &mut input, &data);
            let mut rec = Recorder::new(&ctx, &mut slots);
            let total = sorter.prefix_sum(&mut rec, &buffer, n).unwrap();
            let out = readback.read(&mut rec, &[(&buffer, 4 * u64::from(n)), (&total, 4)]).unwrap();
            let mut expected = Vec::with_capacity(n as usize);
            let mut running = 0u32;
            for v in &data {
                expected.push(running);
                running += v;
            }
            assert_eq!(out[0], expected, "n = {n}");
            assert_eq!(out[1][0], running, "total for n = {n}");
        }
    }

    #[test]
    fn gpu_radix_sort_is_a_stable_sort() {
        let Some(ctx) = test_context() else { return };
        let mut sorter = Sorter::new(&ctx).unwrap();
        let mut slots = Vec::new();
        let mut readback = Readback::new();
        let mut bufs: Vec<GrowBuffer> = (0..4).map(|_| GrowBuffer::new("sort test")).collect();
        let mut rng = SplitMix64::new(2);
        // (length, key bits, distinct keys): full 32-bit keys, few distinct keys (many ties, so
        // stability shows), and lengths that are not multiples of the workgroup size.
        for (n, bits, modulus) in [(1u32, 32u32, 0u64), (300, 32, 0), (1000, 7, 5), (4097, 32, 3), (20_000, 18, 0)] {
            let keys: Vec<u32> = (0..n)
                .map(|_| {
                    let k = rng.next_u64() as u32;
                    let k = if modulus > 0 { (u64::from(k) % modulus) as u32 } else { k };
                    if bits < 32 { k & ((1 << bits) - 1) } else { k }
                })
                .collect();
            let values: Vec<u32> = (0..n).collect();
            let k0 = upload(&ctx, &mut bufs[0], &keys);
            let v0 = upload(&ctx, &mut bufs[1], &values);
            let k1 = bufs[2].ensure(&ctx, 4 * u64::from(n)).unwrap();
            let v1 = bufs[3].ensure(&ctx, 4 * u64::from(n)).unwrap();
            let mut rec = Recorder::new(&ctx, &mut slots);
            let which = sorter.radix_sort(&mut rec, [&k0, &k1], [&v0, &v1], n, bits).unwrap();
            let (ko, vo) = if which == 0 { (&k0, &v0) } else { (&k1, &v1) };
            let out = readback.read(&mut rec, &[(ko, 4 * u64::from(n)), (vo, 4 * u64::from(n))]).unwrap();
            let mut expected: Vec<(u32, u32)> = keys.iter().copied().zip(values.iter().copied()).collect();
            expected.sort_by_key(|&(k, _)| k);
            let got: Vec<(u32, u32)> = out[0].iter().copied().zip(out[1].iter().copied()).collect();
            assert_eq!(got, expected, "n = {n}, bits = {bits}");
        }
    }

    #[test]
    fn bits_for_counts_the_bits_of_the_largest_value() {
        assert_eq!(bits_for(0), 1);
        assert_eq!(bits_for(1), 1);
        assert_eq!(bits_for(2), 1);
        assert_eq!(bits_for(3), 2);
        assert_eq!(bits_for(16), 4);
        assert_eq!(bits_for(17), 5);
    }
}
