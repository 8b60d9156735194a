MODULE MlmdMotion
    ! mlmd <-> IRB120 link: the motion task (protocol version 1, docs/protocol.md).
    ! Load into the motion task T_ROB1, next to MlmdComm.mod in a background task.
    ! It executes the queue in order: MoveAbsJ for points, SetDO for the
    ! gripper; a stop request from MlmdComm (STOP, a lost PC, a refused command)
    ! interrupts it at once: StopMove, ClearPath, empty queue, back to main.

    ! ---------------------------------------------------------------- settings
    ! the tool's digital output, by its name in the I/O configuration
    CONST string MLMD_GRIPPER_SIGNAL:="doMlmdGripper";
    CONST num MLMD_CAP:=16;
    ! the tool on tool0 (suction cup 100 mm long, 0.3 kg): edit for the cell's tool;
    ! MoveAbsJ uses its load for the dynamics, not its TCP
    PERS tooldata mlmdTool:=[TRUE,[[0,0,100],[1,0,0,0]],[0.3,[0,0,50],[1,0,0,0],0,0,0]];
    CONST num S_IDLE:=0;
    CONST num S_MOVING:=1;
    CONST num S_FAULT:=3;

    ! ---------------------------------------------------------------- shared queue
    ! The same declarations are in MlmdComm.mod and MlmdMotion.mod: PERS data of one
    ! name is one value shared by both tasks. A ring of MLMD_CAP slots; MlmdComm writes
    ! slots and mlmdQPut, MlmdMotion executes them and writes mlmdQTaken. Each counter
    ! has one writer; both are set to 0 by every stop (see MlmdComm RequestStop).
    PERS num mlmdQKind{16}:=[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0];
    PERS num mlmdQJoint{16,6}:=[[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0]];
    PERS num mlmdQTime{16}:=[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0];
    PERS num mlmdQFine{16}:=[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0];
    PERS num mlmdQClosed{16}:=[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0];
    PERS num mlmdQDwell{16}:=[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0];
    PERS dnum mlmdQSeq{16}:=[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0];
    PERS num mlmdQPut:=0;
    PERS num mlmdQTaken:=0;
    PERS dnum mlmdLastDone:=0;
    PERS num mlmdState:=0;
    PERS dnum mlmdFaultSeq:=0;
    PERS num mlmdFaultCode:=0;
    PERS num mlmdStopReq:=0;
    PERS num mlmdStopAck:=0;
    PERS dnum mlmdBootId:=0;
    ! ---------------------------------------------------------------- end shared
    VAR signaldo doMlmdGrip;
    VAR intnum stopInt;
    VAR num slot:=1;

    PROC main()
        AliasIO MLMD_GRIPPER_SIGNAL,doMlmdGrip;
        IDelete stopInt;
        CONNECT stopInt WITH StopTrap;
        IPers mlmdStopReq,stopInt;
        IF mlmdStopAck<>mlmdStopReq THEN
            ! a stop asked for while this task was not running
            ClearPath;
            mlmdQTaken:=0;
            mlmdStopAck:=mlmdStopReq;
        ENDIF
        mlmdState:=S_IDLE;
        WHILE TRUE DO
            WaitUntil mlmdQPut>mlmdQTaken\PollRate:=0.01;
            RunNext;
        ENDWHILE
    ENDPROC

    ! Execute the oldest queued command, then count it as done.
    PROC RunNext()
        VAR jointtarget target;
        slot:=(mlmdQTaken MOD MLMD_CAP)+1;
        mlmdState:=S_MOVING;
        IF mlmdQKind{slot}=1 THEN
            target:=CJointT();
            target.robax.rax_1:=mlmdQJoint{slot,1};
            target.robax.rax_2:=mlmdQJoint{slot,2};
            target.robax.rax_3:=mlmdQJoint{slot,3};
            target.robax.rax_4:=mlmdQJoint{slot,4};
            target.robax.rax_5:=mlmdQJoint{slot,5};
            target.robax.rax_6:=mlmdQJoint{slot,6};
            IF mlmdQFine{slot}=1 THEN
                MoveAbsJ target,v1000\T:=mlmdQTime{slot},fine,mlmdTool;
            ELSE
                ! fly by: the next point is usually queued already
                MoveAbsJ target,v1000\T:=mlmdQTime{slot},z1,mlmdTool;
            ENDIF
        ELSE
            ! gripper I/O happens where the motion stream puts it: at the point reached
            WaitRob\InPos;
            SetDO doMlmdGrip,mlmdQClosed{slot};
            WaitTime mlmdQDwell{slot};
        ENDIF
        mlmdLastDone:=mlmdQSeq{slot};
        mlmdQTaken:=mlmdQTaken+1;
        IF mlmdQPut<=mlmdQTaken mlmdState:=S_IDLE;
    ERROR
        ! a motion error (supervision, collision, out of reach): stop, report, and wait
        ! for MlmdComm's stop request, whose trap clears the queue and restarts main
        mlmdFaultSeq:=mlmdQSeq{slot};
        mlmdFaultCode:=ERRNO;
        mlmdState:=S_FAULT;
        StopMove;
        ClearPath;
        StartMove;
        WaitUntil FALSE;
    ENDPROC

    ! Any stop request: stop on the path at once, throw the path and the queue away.
    TRAP StopTrap
        StopMove;
        ClearPath;
        StartMove;
        mlmdQTaken:=0;
        mlmdState:=S_IDLE;
        mlmdStopAck:=mlmdStopReq;
        ExitCycle;
    ENDTRAP
ENDMODULE
