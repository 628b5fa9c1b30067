// The portable vector layer of the CPU kernels: 8- and 16-lane float / int32 groups on every
// instruction set, each lane computing the same IEEE operation, so a result never depends on
// the target.
//
// A group is a GCC/Clang vector type where the target has a register that wide, and otherwise
// a Pair of two half-width groups with the same operators. The pair matters for speed, not
// values: GCC keeps a vector type wider than the widest register in memory (every operation
// becomes loads and stores through the stack, ~20x slower), while the two halves of an
// inlined Pair each live in a register.
//
//   AVX-512:       8 lanes native (ymm), 16 lanes native (zmm)
//   AVX / AVX2:    8 lanes native (ymm), 16 lanes a Pair of 8
//   SSE2 / NEON:   4 lanes native,       8 lanes a Pair of 4, 16 a Pair of 8
#pragma once

#include <cstdint>
#include <cstring>
#include <type_traits>
#include <utility>

namespace gsffcpu {
namespace simd {

template <class H>
struct Pair;

template <class V> struct is_pair : std::false_type {};
template <class H> struct is_pair<Pair<H>> : std::true_type {};

// Lanes of a group (native or pair); every lane is 4 bytes.
template <class V> constexpr int lanes() { return static_cast<int>(sizeof(V) / 4); }

template <class H>
struct Pair {
  H lo, hi;
  Pair() = default;
  constexpr Pair(H l, H h) : lo(l), hi(h) {}
  // A bit cast between same-size groups, as (V)x is on native vector types.
  template <class G, std::enable_if_t<sizeof(G) == sizeof(H), int> = 0>
  explicit Pair(const Pair<G>& o) : lo((H)o.lo), hi((H)o.hi) {}
  auto operator[](int i) const { return i < lanes<H>() ? lo[i] : hi[i - lanes<H>()]; }
};

#define GSFF_PAIR_BINOP(op)                                                                    \
  template <class H>                                                                           \
  inline Pair<H> operator op(const Pair<H>& a, const Pair<H>& b) {                             \
    return Pair<H>(a.lo op b.lo, a.hi op b.hi);                                                \
  }                                                                                            \
  template <class H, class S, std::enable_if_t<std::is_arithmetic_v<S>, int> = 0>              \
  inline Pair<H> operator op(const Pair<H>& a, S b) {                                          \
    return Pair<H>(a.lo op b, a.hi op b);                                                      \
  }                                                                                            \
  template <class H, class S, std::enable_if_t<std::is_arithmetic_v<S>, int> = 0>              \
  inline Pair<H> operator op(S a, const Pair<H>& b) {                                          \
    return Pair<H>(a op b.lo, a op b.hi);                                                      \
  }                                                                                            \
  template <class H, class B>                                                                  \
  inline Pair<H>& operator op##=(Pair<H>& a, const B& b) {                                     \
    return a = a op b;                                                                         \
  }
GSFF_PAIR_BINOP(+)
GSFF_PAIR_BINOP(-)
GSFF_PAIR_BINOP(*)
GSFF_PAIR_BINOP(/)
GSFF_PAIR_BINOP(&)
GSFF_PAIR_BINOP(|)
GSFF_PAIR_BINOP(^)
GSFF_PAIR_BINOP(<<)
GSFF_PAIR_BINOP(>>)
#undef GSFF_PAIR_BINOP

// Comparisons give the int group of the same width (lanes all ones or all zeros).
template <class H> using PairMask = Pair<decltype(std::declval<H>() < std::declval<H>())>;
#define GSFF_PAIR_CMP(op)                                                                      \
  template <class H>                                                                           \
  inline PairMask<H> operator op(const Pair<H>& a, const Pair<H>& b) {                         \
    return PairMask<H>(a.lo op b.lo, a.hi op b.hi);                                            \
  }                                                                                            \
  template <class H, class S, std::enable_if_t<std::is_arithmetic_v<S>, int> = 0>              \
  inline PairMask<H> operator op(const Pair<H>& a, S b) {                                      \
    return PairMask<H>(a.lo op b, a.hi op b);                                                  \
  }                                                                                            \
  template <class H, class S, std::enable_if_t<std::is_arithmetic_v<S>, int> = 0>              \
  inline PairMask<H> operator op(S a, const Pair<H>& b) {                                      \
    return PairMask<H>(a op b.lo, a op b.hi);                                                  \
  }
GSFF_PAIR_CMP(<)
GSFF_PAIR_CMP(<=)
GSFF_PAIR_CMP(>)
GSFF_PAIR_CMP(>=)
GSFF_PAIR_CMP(==)
GSFF_PAIR_CMP(!=)
#undef GSFF_PAIR_CMP

template <class H> inline Pair<H> operator-(const Pair<H>& a) { return Pair<H>(-a.lo, -a.hi); }
template <class H> inline Pair<H> operator~(const Pair<H>& a) { return Pair<H>(~a.lo, ~a.hi); }

// ---- native groups of this target, and the wider ones as pairs ---------------------------
typedef float f4 __attribute__((vector_size(16)));
typedef int32_t i4 __attribute__((vector_size(16)));
typedef float f8n __attribute__((vector_size(32)));
typedef int32_t i8n __attribute__((vector_size(32)));
typedef float f16n __attribute__((vector_size(64)));
typedef int32_t i16n __attribute__((vector_size(64)));

#if defined(__AVX__)
typedef f8n f8;
typedef i8n i8;
#else
typedef Pair<f4> f8;
typedef Pair<i4> i8;
#endif
#if defined(__AVX512F__)
typedef f16n f16;
typedef i16n i16;
#else
typedef Pair<f8> f16;
typedef Pair<i8> i16;
#endif

// The int group of a float group (and the float group of an int group).
template <class V> struct IntOf { typedef decltype(std::declval<V>() < std::declval<V>()) type; };
template <class H> struct IntOf<Pair<H>> { typedef Pair<typename IntOf<H>::type> type; };

// Every lane a (initializer lists: a loop of lane stores compiles to masked moves).
template <class V, class S>
inline V bcast(S a) {
  if constexpr (is_pair<V>::value) {
    typedef decltype(V().lo) H;
    const H h = bcast<H, S>(a);
    return V(h, h);
  } else if constexpr (sizeof(V) == 16) {
    return V{a, a, a, a};
  } else if constexpr (sizeof(V) == 32) {
    return V{a, a, a, a, a, a, a, a};
  } else {
    return V{a, a, a, a, a, a, a, a, a, a, a, a, a, a, a, a};
  }
}

// Unaligned loads and stores (memcpy: no alignment or aliasing assumption). A pair moves
// half by half: a memcpy of the whole struct is lowered to 8-byte integer moves.
template <class V>
inline V vload(const void* p) {
  if constexpr (is_pair<V>::value) {
    typedef decltype(V().lo) H;
    return V(vload<H>(p), vload<H>(static_cast<const char*>(p) + sizeof(H)));
  } else {
    V r;
    std::memcpy(&r, p, sizeof(r));
    return r;
  }
}
template <class V>
inline void vstore(void* p, const V& a) {
  if constexpr (is_pair<V>::value) {
    vstore(p, a.lo);
    vstore(static_cast<char*>(p) + sizeof(a.lo), a.hi);
  } else {
    std::memcpy(p, &a, sizeof(a));
  }
}

// Lane i holds i (as a float in a float group).
template <class V>
inline V lane_index() {
  typedef std::conditional_t<std::is_same_v<V, typename IntOf<V>::type>, int32_t, float> E;
  E v[lanes<V>()];
  for (int i = 0; i < lanes<V>(); ++i) v[i] = static_cast<E>(i);
  return vload<V>(v);
}

// Lane-wise float -> int32 conversion (truncation, as __builtin_convertvector).
template <class V>
inline typename IntOf<V>::type to_int(const V& a) {
  if constexpr (is_pair<V>::value) return typename IntOf<V>::type(to_int(a.lo), to_int(a.hi));
  else return __builtin_convertvector(a, typename IntOf<V>::type);
}

// The halves of a 16-lane group and the reverse (no memory round trip).
template <class W>
inline auto lo_half(const W& a) {
  if constexpr (is_pair<W>::value) return a.lo;
  else return __builtin_shufflevector(a, a, 0, 1, 2, 3, 4, 5, 6, 7);
}
template <class W>
inline auto hi_half(const W& a) {
  if constexpr (is_pair<W>::value) return a.hi;
  else return __builtin_shufflevector(a, a, 8, 9, 10, 11, 12, 13, 14, 15);
}
inline f16 join_halves(const f8& a, const f8& b) {
#if defined(__AVX512F__)
  return __builtin_shufflevector(a, b, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
#else
  return f16(a, b);
#endif
}

}  // namespace simd
}  // namespace gsffcpu
