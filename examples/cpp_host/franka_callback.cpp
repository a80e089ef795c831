// The exported controller in the shape of a Franka torque callback: state in, torque out, the first
// command zero, the torque rate limited. No Python, no JAX, and no libfranka needed to build it: the
// two structs below carry the fields of franka::RobotState and franka::Torques that it uses.
//
// Export a joint-mode controller told the franka loop (docs/real_loop.md, "A Franka torque callback"):
//   ctrl = RealtimeController(params, belief, told_config(config, loop_preset("franka", 7), robot=arm),
//                             reference, robot=arm, dt=1e-3);  ctrl.export("my_export")
// Build (my_export holds fccbf_controller.c and fccbf_controller.h):
//   cc  -O3 -std=c99 -c my_export/fccbf_controller.c -o fccbf_controller.o
//   c++ -O2 -std=c++17 -I my_export examples/cpp_host/franka_callback.cpp fccbf_controller.o -o franka_replay -lm
// Run the replay driver at the bottom (a recorded run instead of a robot):
//   ./franka_replay meas.bin out.bin
// meas.bin: rows of [q (7), dq (7), force (3), tau_J_d (7)] doubles, one per 1 ms tick (force: what the tool
// applies on the surface, base frame, N: a force/torque sensor's reading; Franka's O_F_ext_hat_K is an
// estimate whose sign and frame must be checked against this on the arm, which this example does not do;
// tau_J_d: the robot state's, the torque the robot executes, without gravity);
// out.bin: rows of [tau_J_d (7), status, clipped] doubles, the torque sent each tick.
//
// The franka loop reports the executed torque (its tau_J_d), and the controller told it takes that torque,
// gravity added, as its last input (meas = [q, qd, force, tau_J_d + g(q)]): its observer compares the model
// with what acted, a lost command included, and it plans through the command stage from there. The
// callback applies that stage itself, in libfranka's order and from tau_J_d as libfranka does
// (Robot::control's low-pass at cutoff_hz, then limitRate at max_rate, both against the state's tau_J_d,
// then the torque limits); so in a libfranka program call
// robot.control(callback, /*limit_rate=*/false, /*cutoff_frequency=*/franka::kMaxCutoffFrequency)
// to apply it once, not twice.
//
// In a libfranka program the callback is the control loop's lambda:
//   FccbfTorqueCallback cb;
//   robot.control([&](const franka::RobotState& s, franka::Duration d) -> franka::Torques {
//       fci::RobotState in{s.q, s.dq, s.tau_J_d};
//       fci::Torques t = cb(in, read_force_sensor(), d.toSec());
//       franka::Torques out(t.tau_J);
//       return t.motion_finished ? franka::MotionFinished(out) : out;
//   });
#include <array>
#include <cmath>
#include <cstdio>
#include <vector>

#include "fccbf_controller.h"

static_assert(FCCBF_N_JOINTS == 7, "a Franka arm has 7 joints: export the Panda's joint-mode controller");
static_assert(FCCBF_MEAS_SIZE == 24, "a joint-mode export told the franka loop: meas = [q, qd, force, tau_J_d + g]");

namespace fci {
struct RobotState {                 // the fields of franka::RobotState this callback reads
    std::array<double, 7> q{};      // joint position (rad)
    std::array<double, 7> dq{};     // joint velocity (rad/s)
    std::array<double, 7> tau_J_d{};  // the torque the robot executes, without gravity (N m)
};
struct Torques {                    // franka::Torques, and whether to finish the motion
    std::array<double, 7> tau_J{};  // the command, without gravity (the FCI adds it)
    bool motion_finished = false;
};
}  // namespace fci

// Status bits after which the motion is finished, not continued: the input was not finite or the
// controller held its last torque, its parameters are inadmissible, or its sample time is bad.
static const long kStopBits = FCCBF_STATUS_NONFINITE_INPUT | FCCBF_STATUS_HOLD | FCCBF_STATUS_INADMISSIBLE_PARAMS
                              | FCCBF_STATUS_BAD_SAMPLE_TIME;

class FccbfTorqueCallback {
  public:
    // max_rate: the FCI's torque-rate limit (N m/s, libfranka's kMaxTorqueRate); cutoff_hz: libfranka's
    // default command low-pass (kDefaultCutoffFrequency); tau_max: the torque limits (N m)
    explicit FccbfTorqueCallback(double max_rate = 1000.0, double cutoff_hz = 100.0,
                                 std::array<double, 7> tau_max = {87, 87, 87, 87, 12, 12, 12})
        : max_rate_(max_rate), tau_max_(tau_max) {
        const double pi = 3.14159265358979323846;
        gain_ = cutoff_hz > 0 ? FCCBF_DT / (FCCBF_DT + 1.0 / (2.0 * pi * cutoff_hz)) : 1.0;
    }

    fci::Torques operator()(const fci::RobotState& s, const std::array<double, 3>& force, double period_s) {
        double meas[FCCBF_MEAS_SIZE], grav[7];
        fccbf_gravity(s.q.data(), grav);
        for (int i = 0; i < 7; ++i) {
            meas[i] = s.q[i];
            meas[7 + i] = s.dq[i];
            meas[17 + i] = s.tau_J_d[i] + grav[i];   // the executed torque, gravity included
        }
        for (int i = 0; i < 3; ++i) meas[14 + i] = force[i];
        fci::Torques t;
        if (!started_) {            // the first command is zero torque; the controller starts from this state
            fccbf_init(FCCBF_GAINS, meas, state_);
            started_ = true;
            status_ = 0;
            return t;
        }
        if (period_s > 1.5 * FCCBF_DT) ++late_;   // samples were missed: the step still advances one dt
        double out[FCCBF_OUT_SIZE], next[FCCBF_STATE_SIZE];
        fccbf_step(FCCBF_GAINS, state_, FCCBF_SETPOINT, meas, out, next);
        for (int i = 0; i < FCCBF_STATE_SIZE; ++i) state_[i] = next[i];
        status_ = static_cast<long>(out[7]);
        const double step = max_rate_ * FCCBF_DT;
        clipped_ = false;
        for (int i = 0; i < 7; ++i) {   // the low-pass, then limitRate (both from tau_J_d), then the torque limits
            const double last = s.tau_J_d[i];
            double tau = gain_ * (out[i] - grav[i]) + (1.0 - gain_) * last;
            double lim = std::fmin(std::fmax(tau, last - step), last + step);
            lim = std::fmin(std::fmax(lim, -tau_max_[i]), tau_max_[i]);
            clipped_ = clipped_ || std::fabs(lim - tau) > 1e-9;   // more than rounding
            t.tau_J[i] = lim;
        }
        t.motion_finished = (status_ & kStopBits) != 0;
        return t;
    }

    long status() const { return status_; }        // the controller's status bits of the last step
    bool clipped() const { return clipped_; }      // whether the rate or torque limit clipped the last torque
    long late_calls() const { return late_; }

  private:
    double max_rate_, gain_;
    std::array<double, 7> tau_max_;
    bool started_ = false, clipped_ = false;
    long status_ = 0, late_ = 0;
    double state_[FCCBF_STATE_SIZE] = {};
};

int main(int argc, char** argv) {
    if (argc != 3) {
        std::fprintf(stderr, "usage: %s meas.bin out.bin\n", argv[0]);
        return 2;
    }
    std::FILE* in = std::fopen(argv[1], "rb");
    if (!in) { std::perror(argv[1]); return 1; }
    std::vector<double> rows;
    double row[FCCBF_MEAS_SIZE];
    while (std::fread(row, sizeof(double), FCCBF_MEAS_SIZE, in) == FCCBF_MEAS_SIZE)
        rows.insert(rows.end(), row, row + FCCBF_MEAS_SIZE);
    std::fclose(in);
    const size_t ticks = rows.size() / FCCBF_MEAS_SIZE;
    if (ticks == 0) { std::fprintf(stderr, "%s: no complete row\n", argv[1]); return 1; }

    FccbfTorqueCallback cb;
    std::vector<double> outs;
    size_t clipped = 0, k = 0;
    for (; k < ticks; ++k) {
        const double* m = &rows[k * FCCBF_MEAS_SIZE];
        fci::RobotState s;
        for (int i = 0; i < 7; ++i) { s.q[i] = m[i]; s.dq[i] = m[7 + i]; s.tau_J_d[i] = m[17 + i]; }
        fci::Torques t = cb(s, {m[14], m[15], m[16]}, k == 0 ? 0.0 : FCCBF_DT);
        outs.insert(outs.end(), t.tau_J.begin(), t.tau_J.end());
        outs.push_back(static_cast<double>(cb.status()));
        outs.push_back(cb.clipped() ? 1.0 : 0.0);
        clipped += cb.clipped();
        if (t.motion_finished) { ++k; break; }
    }
    std::FILE* o = std::fopen(argv[2], "wb");
    if (!o) { std::perror(argv[2]); return 1; }
    std::fwrite(outs.data(), sizeof(double), outs.size(), o);
    std::fclose(o);
    std::printf("%zu ticks, %zu clipped by the callback, %s\n", k, clipped,
                k < ticks ? "the motion finished on a stop bit" : "ran to the end");
    return 0;
}
