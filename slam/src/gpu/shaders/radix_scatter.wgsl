// radix_scatter: second step of one 4-bit LSD radix-sort pass. One thread per key,
// WORKGROUP_SIZE (256) keys per workgroup, the same blocks as radix_count. Each key goes to
// offsets[digit * num_blocks + block] (the scanned counts) plus its rank among the keys of the
// same digit earlier in its block, which keeps the pass stable. The ranks come from one
// Hillis-Steele scan over 16 packed 16-bit counters per thread (8 u32 words: digit d lives in
// word d / 2, half d % 2); a block has at most 256 keys, so no counter overflows. No subgroup
// operations, so no assumption about the subgroup size.

const WORDS: u32 = 8u;

@group(0) @binding(0) var<uniform> u: RadixParams;
@group(0) @binding(1) var<storage, read> keys_in: array<u32>;
@group(0) @binding(2) var<storage, read> values_in: array<u32>;
@group(0) @binding(3) var<storage, read> offsets: array<u32>;
@group(0) @binding(4) var<storage, read_write> keys_out: array<u32>;
@group(0) @binding(5) var<storage, read_write> values_out: array<u32>;

// Word w of thread t at w * WORKGROUP_SIZE + t.
var<workgroup> packed: array<u32, 2048>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lidx: u32) {
    let block = wid.x + wid.y * nwg.x;
    let i = block * WORKGROUP_SIZE + lidx;
    let valid = i < u.n;
    var key = 0u;
    var digit = 0u;
    var own: array<u32, WORDS>;
    for (var w = 0u; w < WORDS; w++) {
        own[w] = 0u;
    }
    if valid {
        key = keys_in[i];
        digit = (key >> u.shift) & (RADIX - 1u);
        own[digit / 2u] = 1u << (16u * (digit % 2u));
    }
    var running = own;
    for (var w = 0u; w < WORDS; w++) {
        packed[w * WORKGROUP_SIZE + lidx] = running[w];
    }
    workgroupBarrier();
    for (var offset = 1u; offset < WORKGROUP_SIZE; offset *= 2u) {
        var add: array<u32, WORDS>;
        for (var w = 0u; w < WORDS; w++) {
            add[w] = 0u;
            if lidx >= offset {
                add[w] = packed[w * WORKGROUP_SIZE + lidx - offset];
            }
        }
        workgroupBarrier();
        for (var w = 0u; w < WORDS; w++) {
            running[w] += add[w];
            packed[w * WORKGROUP_SIZE + lidx] = running[w];
        }
        workgroupBarrier();
    }
    if valid {
        let word = digit / 2u;
        let before = ((running[word] - own[word]) >> (16u * (digit % 2u))) & 0xffffu;
        let dst = offsets[digit * u.num_blocks + block] + before;
        keys_out[dst] = key;
        values_out[dst] = values_in[i];
    }
}
