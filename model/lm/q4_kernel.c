/* One decoded token's matrix-vector products on 4-bit weights, for model/lm/q4_kernel.py.

   A weight is Q4_1's w = d * q + m, one d and m per group of 32 along K, q in [0, 15]. Per row n:

       out[n] = sum_g d[n,g] * sum_i q[n,g,i] x[g,i]  +  m[n,g] * sum_i x[g,i]

   The input is rounded once a call to 15-bit integers per group (x ~ xs[g] * x15[g,i], xs[g] =
   max|x[g]| / 16383), so the inner sum is an exact integer dot: it moves an input by at most 2^-15 of its
   group's largest value, where a bf16 kernel moves each input by up to 2^-9 of itself. The scales and
   minimums are float16 (GGUF stores Q4_1's that way, so the file's weights are held exactly); their
   products, the minimums' term (on the unrounded sums of x) and the accumulation are float32.

   The integer dot runs on AVX-512 VNNI's u8 x s8 dot (vpdpbusd, 64 products an instruction): each x15
   is split into a signed high byte and an unsigned low 7 bits, x15 = 128 * hi + lo, and the two dots
   are combined in int32. That is what makes it cheaper than dequantizing to floats: per 64 weights a
   load, three byte operations and two dots, against a widening, a conversion and a multiply-add per
   16 weights.

   Layout (model/lm/q4_kernel.py packs it): the groups of a row in pairs, 32 bytes a pair, byte j
   holding q[2p][j] in its low nibble and q[2p + 1][j] in its high nibble; a row with an odd number of
   groups is padded with a zero group. d and m are float16 (N, G_padded). Built with -O3 -march=native
   on the machine that runs it; without AVX-512 VNNI the portable loop computes the same integers. */

#include <math.h>
#include <stdint.h>
#include <string.h>

#if !defined(Q4_PORTABLE) && defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VNNI__)
#include <immintrin.h>
#define Q4_VNNI 1
#endif

#define GROUP 32
#define MAX_K 16384
#define MAX_G (MAX_K / GROUP)
#define X_LIMIT 16383.0f

int q4_group_size(void) { return GROUP; }
int q4_max_k(void) { return MAX_K; }
int q4_vectorized(void) {
#ifdef Q4_VNNI
    return 1;
#else
    return 0;
#endif
}

/* x (K,) -> hi, lo (G_padded * 32,) bytes, xs and sx (G_padded,); padding groups are zero. */
static void prepare(const float *x, int64_t K, int64_t Gp, int8_t *hi, uint8_t *lo, float *xs, float *sx) {
    const int64_t G = K / GROUP;
    for (int64_t g = 0; g < G; g++) {
        const float *xg = x + g * GROUP;
        float top = 0.0f, sum = 0.0f;
        for (int i = 0; i < GROUP; i++) {
            float a = fabsf(xg[i]);
            top = a > top ? a : top;
            sum += xg[i];
        }
        float step = top / X_LIMIT;
        float inverse = step > 0.0f ? 1.0f / step : 0.0f;
        for (int i = 0; i < GROUP; i++) {
            float r = nearbyintf(xg[i] * inverse);
            r = r > X_LIMIT ? X_LIMIT : (r < -X_LIMIT ? -X_LIMIT : r);
            int32_t v = (int32_t)r;
            int32_t h = v >> 7;  // arithmetic: floor(v / 128), in [-128, 127]
            hi[g * GROUP + i] = (int8_t)h;
            lo[g * GROUP + i] = (uint8_t)(v - 128 * h);  // in [0, 127]
        }
        xs[g] = step;
        sx[g] = sum;
    }
    for (int64_t g = G; g < Gp; g++) {
        memset(hi + g * GROUP, 0, GROUP);
        memset(lo + g * GROUP, 0, GROUP);
        xs[g] = 0.0f;
        sx[g] = 0.0f;
    }
}

static float minimums(const _Float16 *m, const float *sx, int64_t Gp) {
    float total = 0.0f;
    for (int64_t g = 0; g < Gp; g++) total += (float)m[g] * sx[g];
    return total;
}

#ifdef Q4_VNNI
#define ROWS 4
/* One row's float16 values times xs (G_padded,) into float32 scales, and the minimums' term, 16 groups
   an instruction. */
static float row_scales(const _Float16 *d, const _Float16 *m, const float *xs, const float *sx, int64_t Gp,
                        float *scales) {
    __m512 minimum = _mm512_setzero_ps();
    for (int64_t g = 0; g < Gp; g += 16) {
        __mmask16 k = Gp - g >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << (Gp - g)) - 1);
        __m512 dv = _mm512_cvtph_ps(_mm256_maskz_loadu_epi16(k, d + g));
        __m512 mv = _mm512_cvtph_ps(_mm256_maskz_loadu_epi16(k, m + g));
        _mm512_mask_storeu_ps(scales + g, k, _mm512_mul_ps(dv, _mm512_maskz_loadu_ps(k, xs + g)));
        minimum = _mm512_fmadd_ps(mv, _mm512_maskz_loadu_ps(k, sx + g), minimum);
    }
    return _mm512_reduce_add_ps(minimum);
}

/* ROWS rows at a time share each pair's input loads. */
static void rows_vnni(const uint8_t *q, const _Float16 *d, const _Float16 *m, int64_t Gp, const int8_t *hi,
                      const uint8_t *lo, const float *xs, const float *sx, float *out) {
    const __m256i nibble = _mm256_set1_epi8(0x0F);
    float scales[ROWS][MAX_G + 16];
    float mins[ROWS];
    __m512 acc[ROWS];
    for (int r = 0; r < ROWS; r++) {
        mins[r] = row_scales(d + r * Gp, m + r * Gp, xs, sx, Gp, scales[r]);
        acc[r] = _mm512_setzero_ps();
    }
    const int64_t row_bytes = Gp * 16;
    for (int64_t p = 0; p < Gp / 2; p++) {
        // The second operand of vpdpbusd is the signed one: the x bytes; the 4-bit q are unsigned.
        __m512i xh = _mm512_loadu_si512((const void *)(hi + p * 64));
        __m512i xl = _mm512_loadu_si512((const void *)(lo + p * 64));
        for (int r = 0; r < ROWS; r++) {
            __m256i b = _mm256_loadu_si256((const __m256i *)(q + r * row_bytes + p * 32));
            __m256i qa = _mm256_and_si256(b, nibble);
            __m256i qb = _mm256_and_si256(_mm256_srli_epi16(b, 4), nibble);
            __m512i qq = _mm512_inserti64x4(_mm512_castsi256_si512(qa), qb, 1);  // group 2p, then 2p + 1
            __m512i dh = _mm512_dpbusd_epi32(_mm512_setzero_si512(), qq, xh);
            __m512i dl = _mm512_dpbusd_epi32(_mm512_setzero_si512(), qq, xl);
            __m512i dot = _mm512_add_epi32(_mm512_slli_epi32(dh, 7), dl);  // lanes 0-7: 2p, 8-15: 2p + 1
            __m512 scale = _mm512_mask_blend_ps((__mmask16)0xFF00, _mm512_set1_ps(scales[r][2 * p]),
                                                _mm512_set1_ps(scales[r][2 * p + 1]));
            acc[r] = _mm512_fmadd_ps(_mm512_cvtepi32_ps(dot), scale, acc[r]);
        }
    }
    for (int r = 0; r < ROWS; r++) out[r] = _mm512_reduce_add_ps(acc[r]) + mins[r];
}
#endif

static float row_portable(const uint8_t *q, const _Float16 *d, const _Float16 *m, int64_t Gp, const int8_t *hi,
                          const uint8_t *lo, const float *xs, const float *sx) {
    float total = 0.0f;
    for (int64_t p = 0; p < Gp / 2; p++) {
        const uint8_t *b = q + p * 32;
        for (int half = 0; half < 2; half++) {
            const int64_t g = 2 * p + half;
            int32_t dot = 0;
            for (int j = 0; j < GROUP; j++) {
                int32_t qj = half ? (b[j] >> 4) : (b[j] & 0x0F);
                dot += qj * (128 * (int32_t)hi[g * GROUP + j] + (int32_t)lo[g * GROUP + j]);
            }
            total += (float)dot * ((float)d[g] * xs[g]);
        }
    }
    return total + minimums(m, sx, Gp);
}

/* out (N,) = W x for x (K,), W in the layout above with G_padded = Gp groups a row. Returns 0, or -1
   when K is not a whole number of groups, is above MAX_K, or does not fit Gp. */
int q4_gemv(const float *x, int64_t K, const uint8_t *q, const _Float16 *d, const _Float16 *m, int64_t N,
            int64_t Gp, float *out) {
    if (K <= 0 || K % GROUP != 0 || K > MAX_K || Gp % 2 != 0 || Gp < K / GROUP || Gp > K / GROUP + 1)
        return -1;
    int8_t hi[MAX_K + GROUP] __attribute__((aligned(64)));
    uint8_t lo[MAX_K + GROUP] __attribute__((aligned(64)));
    float xs[MAX_G + 1], sx[MAX_G + 1];
    prepare(x, K, Gp, hi, lo, xs, sx);
    const int64_t row_bytes = Gp * 16;
    int64_t n = 0;
#ifdef Q4_VNNI
    for (; n + ROWS <= N; n += ROWS) rows_vnni(q + n * row_bytes, d + n * Gp, m + n * Gp, Gp, hi, lo, xs, sx, out + n);
#endif
    for (; n < N; n++) out[n] = row_portable(q + n * row_bytes, d + n * Gp, m + n * Gp, Gp, hi, lo, xs, sx);
    return 0;
}

/* One matrix of a decoding step: (N, K) in the layout above, with its bias (N,) or NULL. */
typedef struct {
    const uint8_t *q;
    const _Float16 *d;
    const _Float16 *m;
    const float *bias;
    int64_t N, K, Gp;
} q4_matrix;

static int matrix_gemv(const q4_matrix *w, const float *x, float *out) {
    int rc = q4_gemv(x, w->K, w->q, w->d, w->m, w->N, w->Gp, out);
    if (rc == 0 && w->bias != NULL)
        for (int64_t n = 0; n < w->N; n++) out[n] += w->bias[n];
    return rc;
}

/* RMSNorm as Llama computes it: x / sqrt(mean(x^2) + eps) * weight. */
static void rms_norm(const float *x, int64_t n, const float *weight, float eps, float *out) {
    float squares = 0.0f;
    for (int64_t i = 0; i < n; i++) squares += x[i] * x[i];
    const float inverse = 1.0f / sqrtf(squares / (float)n + eps);
    for (int64_t i = 0; i < n; i++) out[i] = x[i] * inverse * weight[i];
}

/* The attention's input of one Llama layer: qkv (qkv.N,) = W_qkv rms_norm(x) + bias. scratch: K floats. */
static int attention_input(const float *x, const float *norm, float eps, const q4_matrix *qkv, float *out,
                       float *scratch) {
    rms_norm(x, qkv->K, norm, eps, scratch);
    return matrix_gemv(qkv, scratch, out);
}

/* The rest of one Llama layer, in place on the residual stream x (hidden,): x += W_o attended; then
   x += W_down (silu(gate) * up), (gate, up) = W_gate_up rms_norm(x). scratch: 2 * intermediate + hidden
   floats. */
static int layer_output(float *x, const float *attended, const q4_matrix *o, const float *norm, float eps,
                    const q4_matrix *gate_up, const q4_matrix *down, float *scratch) {
    const int64_t hidden = o->N, intermediate = down->K;
    if (gate_up->N != 2 * intermediate || gate_up->K != hidden || down->N != hidden) return -1;
    float *h = scratch, *gu = scratch + hidden;
    if (matrix_gemv(o, attended, h) != 0) return -1;
    for (int64_t i = 0; i < hidden; i++) x[i] += h[i];
    rms_norm(x, hidden, norm, eps, h);
    if (matrix_gemv(gate_up, h, gu) != 0) return -1;
    for (int64_t i = 0; i < intermediate; i++) {
        const float g = gu[i];
        gu[i] = g / (1.0f + expf(-g)) * gu[intermediate + i];
    }
    if (matrix_gemv(down, gu, h) != 0) return -1;
    for (int64_t i = 0; i < hidden; i++) x[i] += h[i];
    return 0;
}

/* ---------------------------------------------------------------------------------------------
   One token through a whole Llama-family decoder (model.lm.packed.DecodeStep with this kernel): per layer
   the norms and matrices above, rotary q and k, the new key and value written into the layer's KV
   buffers, and attention over the cached keys, all in float32 but for the matrices' input rounding. */

typedef struct {
    q4_matrix qkv, o, gate_up, down;
    const float *input_norm, *post_norm;
    float eps;
    float *keys, *values;  // (kv_heads, capacity, head_dim) each: the layer's KV cache buffers
    int64_t capacity;
} q4_layer;

typedef struct {
    int64_t hidden, heads, kv_heads, head_dim, intermediate;
    float scaling;  // of the attention scores (head_dim^-0.5)
} q4_shape;

/* Floats of scratch a step needs with `keys` cached keys (the new token's included). */
int64_t q4_step_scratch(const q4_shape *s, int64_t keys) {
    return (s->heads + 2 * s->kv_heads) * s->head_dim + s->heads * s->head_dim + keys + 2 * s->hidden +
           2 * s->intermediate;
}

/* HF's rotary: v * cos + rotate_half(v) * sin, rotate_half(v) = (-v[half:], v[:half]). */
static void rotate(float *v, int64_t D, const float *cos, const float *sin) {
    const int64_t half = D / 2;
    for (int64_t i = 0; i < half; i++) {
        const float a = v[i], b = v[i + half];
        v[i] = a * cos[i] - b * sin[i];
        v[i + half] = b * cos[i + half] + a * sin[i + half];
    }
}

/* 16 partial sums, so that the compiler may vectorize without reordering a single sum. */
static float dot(const float *a, const float *b, int64_t n) {
    int64_t i = 0;
    float total = 0.0f;
#ifdef Q4_VNNI
    __m512 acc = _mm512_setzero_ps();
    for (; i + 16 <= n; i += 16) acc = _mm512_fmadd_ps(_mm512_loadu_ps(a + i), _mm512_loadu_ps(b + i), acc);
    total = _mm512_reduce_add_ps(acc);
#else
    float part[16] = {0};
    for (; i + 16 <= n; i += 16)
        for (int l = 0; l < 16; l++) part[l] += a[i + l] * b[i + l];
    for (int l = 0; l < 16; l++) total += part[l];
#endif
    for (; i < n; i++) total += a[i] * b[i];
    return total;
}

/* x (hidden,): the token's input embedding, replaced by its last hidden state before the final norm.
   `length`: positions already cached; the token's key and value go to position `length` of every
   layer's buffers (the caller checked the room). cos, sin (head_dim,): the token's rotary. With
   n_capture > 0, rows (layers, heads, n_capture) gets each head's attention at the positions `capture`. */
int q4_decode_step(float *x, const q4_shape *s, const q4_layer *layers, int64_t n_layers, int64_t length,
                   const float *cos, const float *sin, const int64_t *capture, int64_t n_capture, float *rows,
                   float *scratch) {
    const int64_t H = s->heads, KV = s->kv_heads, D = s->head_dim, L = length + 1;
    if (H % KV != 0 || D % 2 != 0) return -1;
    float *qkv = scratch, *attended = qkv + (H + 2 * KV) * D, *scores = attended + H * D;
    float *rest = scores + L;  // 2 * hidden + 2 * intermediate: the norms' and the MLP's
    for (int64_t l = 0; l < n_layers; l++) {
        const q4_layer *ly = layers + l;
        if (ly->capacity < L) return -1;
        if (attention_input(x, ly->input_norm, ly->eps, &ly->qkv, qkv, rest) != 0) return -1;
        float *q = qkv, *k = qkv + H * D, *v = qkv + (H + KV) * D;
        for (int64_t h = 0; h < H; h++) rotate(q + h * D, D, cos, sin);
        for (int64_t g = 0; g < KV; g++) {
            rotate(k + g * D, D, cos, sin);
            memcpy(ly->keys + (g * ly->capacity + length) * D, k + g * D, D * sizeof(float));
            memcpy(ly->values + (g * ly->capacity + length) * D, v + g * D, D * sizeof(float));
        }
        for (int64_t h = 0; h < H; h++) {
            const int64_t g = h / (H / KV);  // the key head this query head shares (GQA)
            const float *keys = ly->keys + g * ly->capacity * D, *values = ly->values + g * ly->capacity * D;
            const float *qh = q + h * D;
            float top = -INFINITY;
            for (int64_t j = 0; j < L; j++) {
                scores[j] = dot(qh, keys + j * D, D) * s->scaling;
                top = scores[j] > top ? scores[j] : top;
            }
            float total = 0.0f;
            for (int64_t j = 0; j < L; j++) {
                scores[j] = expf(scores[j] - top);
                total += scores[j];
            }
            const float inverse = 1.0f / total;
            float *out = attended + h * D;
            for (int64_t i = 0; i < D; i++) out[i] = 0.0f;
            for (int64_t j = 0; j < L; j++) {
                const float w = scores[j] * inverse;
                scores[j] = w;
                const float *vj = values + j * D;
                for (int64_t i = 0; i < D; i++) out[i] += w * vj[i];
            }
            if (n_capture > 0)
                for (int64_t c = 0; c < n_capture; c++) rows[(l * H + h) * n_capture + c] = scores[capture[c]];
        }
        if (layer_output(x, attended, &ly->o, ly->post_norm, ly->eps, &ly->gate_up, &ly->down, rest) != 0)
            return -1;
    }
    return 0;
}
