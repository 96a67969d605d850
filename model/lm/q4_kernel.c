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
#include <stdlib.h>
#include <string.h>

#if !defined(Q4_PORTABLE) && defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VNNI__)
#include <immintrin.h>
#define Q4_VNNI 1
#endif

#define GROUP 32
#define MAX_K 65536  // the widest matrix input (7B-class MLPs have 14336-18944); bounds a stack array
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

/* out (T, N) = x W^T for T inputs x (T, K), W in the layout above with G_padded = Gp groups a row: a
   block of rows is multiplied with every input while it is in the cache, so the weights are read from
   memory once for all T, and each input's result is the one a call with that input alone gives, bit for
   bit. Returns 0, or -1 when K is not a whole number of groups, is above MAX_K, does not fit Gp, or the
   inputs' buffers cannot be allocated. */
static int gemm(const float *x, int64_t T, int64_t K, const uint8_t *q, const _Float16 *d, const _Float16 *m,
                int64_t N, int64_t Gp, float *out) {
    if (T <= 0 || K <= 0 || K % GROUP != 0 || K > MAX_K || Gp % 2 != 0 || Gp < K / GROUP || Gp > K / GROUP + 1)
        return -1;
    const int64_t bytes = Gp * GROUP;  // per input, for each of hi and lo
    uint8_t *buffer = aligned_alloc(64, (size_t)(T * (2 * bytes + 2 * Gp * (int64_t)sizeof(float)) + 64) / 64 * 64);
    if (buffer == NULL) return -1;
    int8_t *hi = (int8_t *)buffer;
    uint8_t *lo = buffer + T * bytes;
    float *xs = (float *)(buffer + 2 * T * bytes), *sx = xs + T * Gp;
    for (int64_t t = 0; t < T; t++) prepare(x + t * K, K, Gp, hi + t * bytes, lo + t * bytes, xs + t * Gp, sx + t * Gp);
    const int64_t row_bytes = Gp * 16;
    int64_t n = 0;
#ifdef Q4_VNNI
    for (; n + ROWS <= N; n += ROWS)
        for (int64_t t = 0; t < T; t++)
            rows_vnni(q + n * row_bytes, d + n * Gp, m + n * Gp, Gp, hi + t * bytes, lo + t * bytes, xs + t * Gp,
                      sx + t * Gp, out + t * N + n);
#endif
    for (; n < N; n++)
        for (int64_t t = 0; t < T; t++)
            out[t * N + n] = row_portable(q + n * row_bytes, d + n * Gp, m + n * Gp, Gp, hi + t * bytes,
                                          lo + t * bytes, xs + t * Gp, sx + t * Gp);
    free(buffer);
    return 0;
}

/* out (N,) = W x for one input x (K,); see gemm. */
int q4_gemv(const float *x, int64_t K, const uint8_t *q, const _Float16 *d, const _Float16 *m, int64_t N,
            int64_t Gp, float *out) {
    return gemm(x, 1, K, q, d, m, N, Gp, out);
}

/* One matrix of a decoding step: (N, K) in the layout above, with its bias (N,) or NULL. */
typedef struct {
    const uint8_t *q;
    const _Float16 *d;
    const _Float16 *m;
    const float *bias;
    int64_t N, K, Gp;
} q4_matrix;

/* out (T, N) = x W^T + bias for x (T, K). */
static int matrix_gemm(const q4_matrix *w, const float *x, int64_t T, float *out) {
    int rc = gemm(x, T, w->K, w->q, w->d, w->m, w->N, w->Gp, out);
    if (rc == 0 && w->bias != NULL)
        for (int64_t t = 0; t < T; t++)
            for (int64_t n = 0; n < w->N; n++) out[t * w->N + n] += w->bias[n];
    return rc;
}

/* RMSNorm as Llama computes it: x / sqrt(mean(x^2) + eps) * weight. */
static void rms_norm(const float *x, int64_t n, const float *weight, float eps, float *out) {
    float squares = 0.0f;
    for (int64_t i = 0; i < n; i++) squares += x[i] * x[i];
    const float inverse = 1.0f / sqrtf(squares / (float)n + eps);
    for (int64_t i = 0; i < n; i++) out[i] = x[i] * inverse * weight[i];
}

/* The attention's input of one Llama layer for T tokens: qkv (T, qkv.N) = rms_norm(x) W_qkv^T + bias.
   scratch: T * K floats. */
static int attention_input(const float *x, int64_t T, const float *norm, float eps, const q4_matrix *qkv,
                           float *out, float *scratch) {
    for (int64_t t = 0; t < T; t++) rms_norm(x + t * qkv->K, qkv->K, norm, eps, scratch + t * qkv->K);
    return matrix_gemm(qkv, scratch, T, out);
}

/* The rest of one Llama layer, in place on the residual streams x (T, hidden): x += attended W_o^T; then
   x += (silu(gate) * up) W_down^T, (gate, up) = rms_norm(x) W_gate_up^T. scratch: T * (hidden +
   2 * intermediate) floats. */
static int layer_output(float *x, int64_t T, const float *attended, const q4_matrix *o, const float *norm,
                        float eps, const q4_matrix *gate_up, const q4_matrix *down, float *scratch) {
    const int64_t hidden = o->N, intermediate = down->K;
    if (gate_up->N != 2 * intermediate || gate_up->K != hidden || down->N != hidden) return -1;
    float *h = scratch, *gu = scratch + T * hidden;
    if (matrix_gemm(o, attended, T, h) != 0) return -1;
    for (int64_t i = 0; i < T * hidden; i++) x[i] += h[i];
    for (int64_t t = 0; t < T; t++) rms_norm(x + t * hidden, hidden, norm, eps, h + t * hidden);
    if (matrix_gemm(gate_up, h, T, gu) != 0) return -1;
    for (int64_t t = 0; t < T; t++) {
        float *g = gu + t * 2 * intermediate;
        for (int64_t i = 0; i < intermediate; i++) g[i] = g[i] / (1.0f + expf(-g[i])) * g[intermediate + i];
        // down reads the gated halves packed one token after another
        memmove(gu + t * intermediate, g, intermediate * sizeof(float));
    }
    if (matrix_gemm(down, gu, T, h) != 0) return -1;
    for (int64_t i = 0; i < T * hidden; i++) x[i] += h[i];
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

/* Floats a step of T tokens needs for the norms and the MLP (attention_input, layer_output), per token. */
static int64_t rest_floats(const q4_shape *s) {
    const int64_t widest = s->hidden > s->intermediate ? s->hidden : s->intermediate;
    return s->hidden + 2 * s->intermediate + widest;
}

/* Floats of scratch a step of `tokens` tokens needs with `keys` keys cached after it: q/k/v, the
   attended values, the norms' and MLP's, and one head's scores. */
int64_t q4_step_scratch(const q4_shape *s, int64_t keys, int64_t tokens) {
    return tokens * ((s->heads + 2 * s->kv_heads) * s->head_dim + s->heads * s->head_dim + rest_floats(s)) + keys;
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

/* x (T, hidden): T consecutive tokens' input embeddings, replaced by their last hidden states before the
   final norm. `length`: positions already cached; token t's key and value go to position length + t of
   every layer's buffers (the caller checked the room) and it attends to the keys up to its own. cos, sin
   (T, head_dim): the tokens' rotary. With n_capture > 0, rows (layers, heads, n_capture) gets the last
   token's attention of each head at the positions `capture`. Each token's result is the one T steps of
   one token give, bit for bit. */
int q4_decode_step(float *x, int64_t T, const q4_shape *s, const q4_layer *layers, int64_t n_layers,
                   int64_t length, const float *cos, const float *sin, const int64_t *capture, int64_t n_capture,
                   float *rows, float *scratch) {
    const int64_t H = s->heads, KV = s->kv_heads, D = s->head_dim, L = length + T, width = (H + 2 * KV) * D;
    if (T <= 0 || H % KV != 0 || D % 2 != 0) return -1;
    float *qkv = scratch, *attended = qkv + T * width, *rest = attended + T * H * D;
    float *scores = rest + T * rest_floats(s);
    for (int64_t l = 0; l < n_layers; l++) {
        const q4_layer *ly = layers + l;
        if (ly->capacity < L) return -1;
        if (attention_input(x, T, ly->input_norm, ly->eps, &ly->qkv, qkv, rest) != 0) return -1;
        for (int64_t t = 0; t < T; t++) {
            float *q = qkv + t * width, *k = q + H * D, *v = q + (H + KV) * D;
            const float *c = cos + t * D, *sn = sin + t * D;
            for (int64_t h = 0; h < H; h++) rotate(q + h * D, D, c, sn);
            for (int64_t g = 0; g < KV; g++) {
                rotate(k + g * D, D, c, sn);
                memcpy(ly->keys + (g * ly->capacity + length + t) * D, k + g * D, D * sizeof(float));
                memcpy(ly->values + (g * ly->capacity + length + t) * D, v + g * D, D * sizeof(float));
            }
        }
        for (int64_t t = 0; t < T; t++) {
            const int64_t seen = length + t + 1;  // causal: the keys up to this token's own
            for (int64_t h = 0; h < H; h++) {
                const int64_t g = h / (H / KV);  // the key head this query head shares (GQA)
                const float *keys = ly->keys + g * ly->capacity * D, *values = ly->values + g * ly->capacity * D;
                const float *qh = qkv + t * width + h * D;
                float top = -INFINITY;
                for (int64_t j = 0; j < seen; j++) {
                    scores[j] = dot(qh, keys + j * D, D) * s->scaling;
                    top = scores[j] > top ? scores[j] : top;
                }
                float total = 0.0f;
                for (int64_t j = 0; j < seen; j++) {
                    scores[j] = expf(scores[j] - top);
                    total += scores[j];
                }
                const float inverse = 1.0f / total;
                float *out = attended + (t * H + h) * D;
                for (int64_t i = 0; i < D; i++) out[i] = 0.0f;
                for (int64_t j = 0; j < seen; j++) {
                    const float w = scores[j] * inverse;
                    scores[j] = w;
                    const float *vj = values + j * D;
                    for (int64_t i = 0; i < D; i++) out[i] += w * vj[i];
                }
                if (n_capture > 0 && t == T - 1)
                    for (int64_t c = 0; c < n_capture; c++) rows[(l * H + h) * n_capture + c] = scores[capture[c]];
            }
        }
        if (layer_output(x, T, attended, &ly->o, ly->post_norm, ly->eps, &ly->gate_up, &ly->down, rest) != 0)
            return -1;
    }
    return 0;
}
