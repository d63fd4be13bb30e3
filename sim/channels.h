// LCM channel names of the ReSteer protocol (docs/messages.md), the one place C++ takes them from.
// They must equal tools/simbus.py's constants (tests/test_protocol.py checks).
#pragma once

namespace resteer_channels {
constexpr const char* OBS = "RESTEER_OBS";
constexpr const char* ACTION = "RESTEER_ACTION";
constexpr const char* INSTRUCTION = "RESTEER_INSTRUCTION";
constexpr const char* INSTRUCTION2 = "RESTEER_INSTRUCTION2";  // instruction2_t: a switch with a queue mode
constexpr const char* SIM_CMD = "RESTEER_SIM_CMD";
constexpr const char* SIM_INFO = "RESTEER_SIM_INFO";
constexpr const char* EVENT = "RESTEER_EVENT";
constexpr const char* SAMPLE_REQUEST = "RESTEER_SAMPLE_REQUEST";
constexpr const char* SAMPLE_REPLY = "RESTEER_SAMPLE_REPLY";
constexpr const char* IMAGE_PREFIX = "RESTEER_IMAGE_";  // + camera name
}  // namespace resteer_channels
