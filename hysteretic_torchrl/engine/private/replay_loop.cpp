// The C++ loop over a block's recorded kernel calls (hysteretic_torchrl.engine.private.native):
// a str.format template, its typedefs and calls filled in per block (braces doubled).
#include <cstdint>
#include <cstring>
#include <exception>
extern "C" int replay(void* const* calls, const int64_t* args, int64_t times, char* error,
                      int64_t error_size) {{
{typedefs}
    try {{
        for (int64_t t = 0; t < times; ++t) {{
{calls}
        }}
    }} catch (const std::exception& e) {{  // a kernel's bounds check: raised in Python
        std::strncpy(error, e.what(), error_size - 1);
        return 1;
    }}
    return 0;
}}
