// iiwa-comanip: minimal Sunrise application for one arm (see hw/sunrise/README.md).
// UNTESTED HERE: never compiled or run on a controller by the iiwa-comanip project. Review before use.
//
// Opens an FRI session to the robot PC (the iiwa-comanip daemon is the FRI client) and holds the
// current position under joint impedance, with an FRI joint overlay in POSITION command mode, for as
// long as the session lasts. Edit the constants for each controller.
package comanip;

import static com.kuka.roboticsAPI.motionModel.BasicMotions.positionHold;

import java.util.concurrent.TimeUnit;
import java.util.concurrent.TimeoutException;

import com.kuka.connectivity.fastRobotInterface.ClientCommandMode;
import com.kuka.connectivity.fastRobotInterface.FRIConfiguration;
import com.kuka.connectivity.fastRobotInterface.FRIJointOverlay;
import com.kuka.connectivity.fastRobotInterface.FRISession;
import com.kuka.roboticsAPI.applicationModel.RoboticsAPIApplication;
import com.kuka.roboticsAPI.deviceModel.LBR;
import com.kuka.roboticsAPI.geometricModel.Tool;
import com.kuka.roboticsAPI.motionModel.controlModeModel.JointImpedanceControlMode;

public class CoManipFriHold extends RoboticsAPIApplication {
    /** The robot PC on the KONI network: [arm_link.fri] bind_host of config/robot.toml. */
    private static final String CLIENT_IP = "172.31.1.148";
    /** [arm_link.fri] left_port (30200) on the left arm's controller, right_port (30201) on the right's. */
    private static final int CLIENT_PORT = 30200;
    /** [ms]: 5 = the daemon's 200 Hz loop. */
    private static final int SEND_PERIOD_MS = 5;
    private static final int RECEIVE_MULTIPLIER = 1;
    /** Joint impedance [Nm/rad] and damping ratio, all seven joints. */
    private static final double STIFFNESS = 200.0;
    private static final double DAMPING = 0.7;
    /** Attach the tool's load data (a tool template named TOOL_NAME): then sunrise_load = "tool". */
    private static final boolean ATTACH_TOOL = false;
    private static final String TOOL_NAME = "ComanipTool";
    /** How long to wait for the daemon's answers after the start [s]. */
    private static final int AWAIT_S = 30;

    private LBR lbr;
    private FRISession session;

    @Override
    public void initialize() {
        lbr = getContext().getDeviceFromType(LBR.class);
        if (ATTACH_TOOL) {
            Tool tool = getApplicationData().createFromTemplate(TOOL_NAME);
            tool.attachTo(lbr.getFlange());
        }
        FRIConfiguration config = FRIConfiguration.createRemoteConfiguration(lbr, CLIENT_IP);
        config.setPortOnRemote(CLIENT_PORT);
        config.setSendPeriodMilliSec(SEND_PERIOD_MS);
        config.setReceiveMultiplier(RECEIVE_MULTIPLIER);
        getLogger().info("FRI to " + config.getHostName() + ":" + CLIENT_PORT + ", send period "
                + config.getSendPeriodMilliSec() + " ms, receive multiplier " + config.getReceiveMultiplier());
        session = new FRISession(config);
    }

    @Override
    public void run() {
        try {
            session.await(AWAIT_S, TimeUnit.SECONDS);
        } catch (final TimeoutException e) {
            getLogger().error("no FRI client answered within " + AWAIT_S + " s: is the daemon running? "
                    + e.getLocalizedMessage());
            return;
        }
        getLogger().info("FRI session established; holding position");
        JointImpedanceControlMode mode = new JointImpedanceControlMode(
                STIFFNESS, STIFFNESS, STIFFNESS, STIFFNESS, STIFFNESS, STIFFNESS, STIFFNESS);
        mode.setDampingForAllJoints(DAMPING);
        FRIJointOverlay overlay = new FRIJointOverlay(session, ClientCommandMode.POSITION);
        // -1: no time limit; the motion ends with an error when the session ends (the client stopped answering)
        lbr.move(positionHold(mode, -1, TimeUnit.SECONDS).addMotionOverlay(overlay));
    }

    @Override
    public void dispose() {
        if (session != null) {
            session.close();
        }
        super.dispose();
    }
}
