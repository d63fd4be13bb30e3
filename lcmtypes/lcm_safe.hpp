// Length checks for lcm-gen's C++ decoders (copied into build/lcmgen/cpp/resteer/ by
// lcmtypes/harden_cpp.py, which calls fits() before every resize() of the generated code).
//
// LCM 1.5.3's generated decoders resize a vector to a length read from the message before checking
// that the message holds that many elements, and the coretypes check `sizeof(T) * elements` in int,
// which overflows near 2^28. fits() refuses a length unless the bytes that remain can hold that many
// elements at their smallest encoding, in 64-bit arithmetic, so a decoder never allocates more than
// a small multiple of the message's size and never reads past it (docs/messages.md).
#pragma once
#include <cstdint>
#include <string>
#include <type_traits>
#include <vector>

namespace lcm_safe {

template <class T, class = void>
struct has_encoded_size : std::false_type {};
template <class T>
struct has_encoded_size<T, std::void_t<decltype(std::declval<const T&>()._getEncodedSizeNoHash())>>
    : std::true_type {};

// the fewest bytes one element of type T takes in a message (never less than 1)
template <class T>
inline int64_t min_encoded_bytes() {
  if constexpr (std::is_arithmetic_v<T>) {
    return int64_t(sizeof(T));
  } else if constexpr (std::is_same_v<T, std::string>) {
    return 5;  // int32 length + the terminating NUL
  } else if constexpr (has_encoded_size<T>::value) {
    int64_t n = T()._getEncodedSizeNoHash();  // a default-constructed struct: every array empty
    return n > 0 ? n : 1;
  } else {
    return 1;  // a nested vector (multi-dimensional array): at least one byte, conservatively
  }
}

// may a vector of this type be resized to n elements, with `remaining` bytes left to decode?
template <class V>
inline bool fits(const V&, int64_t n, int64_t remaining) {
  using T = typename V::value_type;
  return n >= 0 && remaining >= 0 && n <= remaining / min_encoded_bytes<T>();
}

}  // namespace lcm_safe
