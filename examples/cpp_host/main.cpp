// A C++ host for the controller exported by `RealtimeController.export(folder)`: no Python, no JAX.
//
// Build (the export folder holds fccbf_controller.c and fccbf_controller.h):
//   cc  -O3 -std=c99 -c my_export/fccbf_controller.c -o fccbf_controller.o
//   c++ -O2 -I my_export examples/cpp_host/main.cpp fccbf_controller.o -o replay -lm
// Run:
//   ./replay meas.bin out.bin [states.bin]
// meas.bin: rows of FCCBF_MEAS_SIZE doubles ([q, qd, force] in joint mode), one per 1 ms tick;
// out.bin: rows of FCCBF_OUT_SIZE doubles ([tau, status, h, h_dot, violation, force used]);
// states.bin (optional, to check against a recorded run): rows of FCCBF_STATE_SIZE doubles, the state
// to call each tick with instead of the one the previous call returned.
// In a robot driver, the loop body below is the torque callback: one fccbf_step per tick.
#include <chrono>
#include <cstdio>
#include <vector>

#include "fccbf_controller.h"

int main(int argc, char **argv) {
    if (argc != 3 && argc != 4) {
        std::fprintf(stderr, "usage: %s meas.bin out.bin [states.bin]\n", argv[0]);
        return 2;
    }
    std::FILE *in = std::fopen(argv[1], "rb");
    if (!in) { std::perror(argv[1]); return 1; }
    std::vector<double> meas;
    double row[FCCBF_MEAS_SIZE];
    while (std::fread(row, sizeof(double), FCCBF_MEAS_SIZE, in) == FCCBF_MEAS_SIZE)
        meas.insert(meas.end(), row, row + FCCBF_MEAS_SIZE);
    std::fclose(in);
    const size_t ticks = meas.size() / FCCBF_MEAS_SIZE;
    if (ticks == 0) { std::fprintf(stderr, "%s: no complete row\n", argv[1]); return 1; }

    std::vector<double> given;
    if (argc == 4) {
        std::FILE *s = std::fopen(argv[3], "rb");
        if (!s) { std::perror(argv[3]); return 1; }
        double srow[FCCBF_STATE_SIZE];
        while (std::fread(srow, sizeof(double), FCCBF_STATE_SIZE, s) == FCCBF_STATE_SIZE)
            given.insert(given.end(), srow, srow + FCCBF_STATE_SIZE);
        std::fclose(s);
        if (given.size() / FCCBF_STATE_SIZE < ticks) { std::fprintf(stderr, "%s: too few rows\n", argv[3]); return 1; }
    }

    double state[FCCBF_STATE_SIZE], next[FCCBF_STATE_SIZE], out[FCCBF_OUT_SIZE];
    fccbf_init(FCCBF_GAINS, meas.data(), state);          // the state from the first sample's q, qd
    std::vector<double> outs(ticks * FCCBF_OUT_SIZE);
    double worst_us = 0.0;
    for (size_t k = 0; k < ticks; ++k) {
        if (!given.empty())
            for (int i = 0; i < FCCBF_STATE_SIZE; ++i) state[i] = given[k * FCCBF_STATE_SIZE + i];
        auto t0 = std::chrono::steady_clock::now();
        fccbf_step(FCCBF_GAINS, state, FCCBF_SETPOINT, &meas[k * FCCBF_MEAS_SIZE], out, next);
        auto us = std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now() - t0).count();
        if (us > worst_us) worst_us = us;
        for (int i = 0; i < FCCBF_STATE_SIZE; ++i) state[i] = next[i];
        for (int i = 0; i < FCCBF_OUT_SIZE; ++i) outs[k * FCCBF_OUT_SIZE + i] = out[i];
    }
    std::FILE *o = std::fopen(argv[2], "wb");
    if (!o) { std::perror(argv[2]); return 1; }
    std::fwrite(outs.data(), sizeof(double), outs.size(), o);
    std::fclose(o);
    std::printf("%zu ticks, slowest step %.1f us\n", ticks, worst_us);
    return 0;
}
